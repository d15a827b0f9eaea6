"""Input/output at the edges of a run: snapshots, checkpoints, diagnostics."""
