"""Parameter sweeps on a Dask cluster: ``sphsim sweep CONFIG --grid KEY=V1,V2 ...``.

Every grid point is one ordinary run (``sphsim run``) in ``DIR/<key=value,key=value>/`` (full
dotted keys, in the order given: the ``--grid`` keys, then the ``--zip`` keys).  Each point is
one dask.distributed task that starts ``sphsim run`` as a subprocess with
``NUMBA_NUM_THREADS = --threads-per-run``, so runs are isolated from each other and from the
worker, a crash of one point is contained, and an interrupted point resumes from its own
checkpoints (``--resume``).  By default the tasks go to a ``LocalCluster`` of ``--workers``
single-threaded worker processes; ``--scheduler tcp://host:8786`` sends them to an existing
cluster instead (its workers must see the same filesystem and have sphsim installed).

Book-keeping lives in the point directories, so a sweep can be killed and rerun at any time:

- ``POINTDIR/.sweep_done``  JSON written by the task when its run exits: exit code, message,
  wall time, t_end.  Exit 0 (finished) or 3 (unphysical) with the same t_end: skipped on rerun.
- ``POINTDIR/.sweep_lock``  JSON {host, pid} while a run is in progress; a rerun on the same
  host waits for a live one (a run left behind by a killed sweep) and ignores a stale one.
- a point without a marker but with a checkpoint is continued with ``--resume``; one with a
  config but no checkpoint (killed before its first checkpoint) is restarted (``--overwrite``).

Every point's config is validated in the parent before anything runs: a bad point (e.g.
``physics.eos.gamma=0.5``) gets status ``failed`` with the config error and the others run.
``DIR/summary.csv`` is rewritten (atomically) as points finish; :func:`read_summary` reads it.
"""
from __future__ import annotations

import csv
import itertools
import json
import yaml
import math
import os
import re
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from typing import List, Optional

import typer

DONE = ".sweep_done"
LOCK = ".sweep_lock"
RUN_LOG = "sweep_run.txt"
FIXED_COLUMNS = ["status", "wall_s", "time", "steps", "energy_error", "n_sink"]
METRIC_COLUMNS = ["rho_max", "rho_max_ratio", "r_half", "r_half_ratio", "snapshot_time"]
TAIL_COLUMNS = ["message"]
STATUS = {0: "finished", 3: "unphysical", 130: "interrupted"}


# ------------------------------------------------------------------------- grid parsing
def split_values(text: str) -> list[str]:
    """Split ``"0.1,0.2,[1,2]"`` at top-level commas (not inside [], {}, () or quotes)."""
    out, cur, depth, quote = [], [], 0, None
    for ch in text:
        if quote:
            cur.append(ch)
            if ch == quote:
                quote = None
            continue
        if ch in "'\"":
            quote = ch
        elif ch in "[{(":
            depth += 1
        elif ch in "]})":
            depth -= 1
            if depth < 0:
                raise ValueError(f"'{text}' closes a bracket that was never opened: check the [ ], {{ }} and ( )")
        elif ch == "," and depth == 0:
            out.append("".join(cur).strip())
            cur = []
            continue
        cur.append(ch)
    if depth != 0 or quote:
        raise ValueError(f"'{text}' leaves a bracket or quote open: check the [ ], {{ }}, ( ) and quotes")
    out.append("".join(cur).strip())
    return out


def parse_axis(item: str, opt: str = "--grid") -> tuple[str, list[str]]:
    """``'physics.eos.K=0.1,1'`` -> ``('physics.eos.K', ['0.1', '1'])``; ValueError on bad syntax."""
    from sphsim.config import ConfigError
    if "=" not in item:
        raise ConfigError(f"{opt} '{item}' is not KEY=V1,V2,...; write e.g. {opt} physics.eos.K=0.1,1,10")
    key, vals = item.split("=", 1)
    key = key.strip()
    if not key or not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*", key):
        raise ConfigError(f"{opt} '{item}': '{key}' is not a dotted config key (e.g. physics.eos.K)")
    try:
        values = split_values(vals)
    except ValueError as e:
        raise ConfigError(f"{opt} {key}: {e}")
    if any(v == "" for v in values):
        raise ConfigError(f"{opt} '{item}': empty value in the list; write {opt} {key}=V1,V2,... "
                          f"with no empty entries")
    if len(set(values)) != len(values):
        raise ConfigError(f"{opt} '{item}': a value is repeated; each grid value must appear once")
    import yaml
    for v in values:
        try:
            yaml.safe_load(v)
        except yaml.YAMLError as e:
            raise ConfigError(f"{opt} {key}: value '{v}' is not valid YAML ({e})")
    return key, values


_UNSAFE = re.compile(r"[^A-Za-z0-9._+\-=,\[\]]")


def point_name(values: list[tuple[str, str]]) -> str:
    """Directory name of a point: ``key=value,key=value`` (characters unsafe in paths -> '_')."""
    return ",".join(f"{k}={_UNSAFE.sub('_', v)}" for k, v in values)


@dataclass
class Point:
    values: list  # [(key, value text)] in column order
    name: str = ""
    dir: str = ""
    error: Optional[str] = None      # config validation error (status failed, never run)
    t_end: Optional[float] = None
    cfg: Optional[dict] = None       # the resolved config of the point
    action: str = "fresh"            # fresh | resume | overwrite | skip | invalid
    row: dict = field(default_factory=dict)

    @property
    def sets(self) -> list[str]:
        return [f"{k}={v}" for k, v in self.values]


def expand_grid(grid: list[str] | None, zips: list[str] | None) -> tuple[list[str], list[list[tuple[str, str]]]]:
    """Cartesian product of the ``--grid`` axes, times one axis of the ``--zip`` keys (varied
    together).  Returns (keys in column order, list of points as [(key, value)])."""
    from sphsim.config import ConfigError
    axes: list[list[list[tuple[str, str]]]] = []
    keys: list[str] = []
    for item in grid or []:
        k, vals = parse_axis(item, "--grid")
        if k in keys:
            raise ConfigError(f"--grid key '{k}' is given twice; list all its values in one --grid {k}=V1,V2,...")
        keys.append(k)
        axes.append([[(k, v)] for v in vals])
    zk, zv = [], []
    for item in zips or []:
        k, vals = parse_axis(item, "--zip")
        if k in keys or k in zk:
            raise ConfigError(f"--zip key '{k}' is given twice (or also in --grid); each key may vary along one axis only")
        zk.append(k)
        zv.append(vals)
    if zk:
        n = {len(v) for v in zv}
        if len(n) != 1:
            lens = ", ".join(f"{k}: {len(v)}" for k, v in zip(zk, zv))
            raise ConfigError(f"--zip lists must all have the same length, got {lens}; zipped keys vary together")
        keys += zk
        axes.append([list(zip(zk, vs)) for vs in zip(*zv)])
    if not axes:
        raise ConfigError("sweep needs at least one --grid KEY=V1,V2,... (or --zip); e.g. --grid physics.eos.K=0.1,1,10")
    points = [sum(combo, []) for combo in itertools.product(*axes)]
    return keys, points


def _flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        full = f"{prefix}{k}"
        out[full] = v
        if isinstance(v, dict):
            out.update(_flatten(v, full + "."))
    return out


def check_keys(base_cfg: dict, keys: list[str], set_keys: list[str]) -> None:
    """Every swept key must exist in the resolved config (or lie under a null section such as
    ``physics.external_potential``); raise ConfigError naming the closest valid key otherwise."""
    import difflib
    from sphsim.config import ConfigError
    flat = _flatten(base_cfg)
    for k in keys:
        if k in set_keys:
            raise ConfigError(f"key '{k}' is both swept and given with --set; drop one of them")
        if k in flat:
            if isinstance(flat[k], dict):
                leaf = next((c for c, v in flat.items() if c.startswith(k + ".") and not isinstance(v, dict)),
                            f"{k}.KEY")
                raise ConfigError(f"swept key '{k}' is a section, not a value; sweep one of its keys, "
                                  f"e.g. {leaf}")
            continue
        parts = k.split(".")
        if any(".".join(parts[:i]) in flat and flat[".".join(parts[:i])] is None for i in range(1, len(parts))):
            continue
        leaves = [c for c, v in flat.items() if not isinstance(v, dict)]
        m = difflib.get_close_matches(k, leaves, n=1, cutoff=0.5)
        hint = f" Did you mean '{m[0]}'?" if m else " Run `sphsim config CONFIG --explain` for the keys."
        raise ConfigError(f"unknown swept key '{k}'.{hint}")


# ------------------------------------------------------------------------- worker side
def _child() -> None:
    """Entry point of a run subprocess: stop with the worker that started it, then ``sphsim run``.

    Linux PR_SET_PDEATHSIG delivers SIGUSR1 when the parent thread dies -- once per thread of
    the dying worker, as the child is reparented from thread to thread -- so the handler turns
    the first one into a single SIGINT (the run writes a checkpoint and exits 130) and ignores
    the rest (a second SIGINT would abort the run while it writes that checkpoint)."""
    fired = []
    # a LocalCluster worker ignores SIGINT (a terminal's Ctrl-C); its runs must not inherit that,
    # or the stop the sweep sends (SIGUSR1 -> SIGINT) would be lost before the run's own handler
    signal.signal(signal.SIGINT, signal.default_int_handler)

    def on_parent_death(signum, frame):
        if not fired:
            fired.append(signum)
            os.kill(os.getpid(), signal.SIGINT)
    try:
        signal.signal(signal.SIGUSR1, on_parent_death)
        import ctypes
        ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGUSR1))  # PR_SET_PDEATHSIG
        if os.getppid() != int(os.environ.get("SPHSIM_SWEEP_PARENT", os.getppid())):
            sys.exit(130)  # the parent died before prctl took effect
    except (AttributeError, OSError):
        pass
    sys.argv = ["sphsim"] + sys.argv[1:]
    from sphsim.cli import main
    main()


def _read_json(path: str) -> Optional[dict]:
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, ValueError):
        return None


def _write_json(path: str, obj: dict) -> None:
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(obj, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def run_point(config: str, pointdir: str, sets: list[str], action: str, threads: int,
              t_end: Optional[float] = None, max_steps: Optional[int] = None, cwd: Optional[str] = None) -> dict:
    """Run one point (in a Dask worker): ``sphsim run CONFIG --out POINTDIR --set ... --quiet``
    as a subprocess with NUMBA_NUM_THREADS=threads; write POINTDIR/.sweep_done; return it."""
    os.makedirs(pointdir, exist_ok=True)
    if os.path.exists(os.path.join(pointdir, DONE)):
        os.remove(os.path.join(pointdir, DONE))
    _wait_for_lock(pointdir)
    action = run_action(pointdir)  # decided here: a task Dask retries after a worker died resumes
    cmd = [sys.executable, "-c", "from sphsim.sweep import _child; _child()", "run", config,
           "--out", pointdir, "--quiet"]
    for s in sets:
        cmd += ["--set", s]
    if action == "resume":
        cmd.append("--resume")
    elif action == "overwrite":
        cmd.append("--overwrite")
    if max_steps is not None:
        cmd += ["--max-steps", str(max_steps)]
    env = dict(os.environ)
    t = str(max(1, int(threads)))
    env.update(NUMBA_NUM_THREADS=t, OMP_NUM_THREADS=t, OPENBLAS_NUM_THREADS=t, MKL_NUM_THREADS=t,
               SPHSIM_SWEEP_PARENT=str(os.getpid()))
    t0 = time.perf_counter()
    with open(os.path.join(pointdir, RUN_LOG), "a") as logf:
        logf.write(f"$ {' '.join(cmd[3:])}  # {action}, NUMBA_NUM_THREADS={t}, host {socket.gethostname()}\n")
        logf.flush()
        proc = subprocess.Popen(cmd, stdout=logf, stderr=subprocess.PIPE, text=True, env=env,
                                cwd=cwd if cwd and os.path.isdir(cwd) else None,
                                start_new_session=True)  # a terminal's Ctrl-C reaches it only via its worker
        _write_json(os.path.join(pointdir, LOCK), {"host": socket.gethostname(), "pid": proc.pid})
        _, err = proc.communicate()
        logf.write(err)
    code = proc.returncode
    if code < 0:  # killed by a signal
        code = 128 - code
    msg = _message(err, pointdir, code)
    res = {"exit_code": code, "message": msg, "elapsed_s": time.perf_counter() - t0, "t_end": t_end,
           "action": action, "host": socket.gethostname()}
    _write_json(os.path.join(pointdir, DONE), res)
    try:
        os.remove(os.path.join(pointdir, LOCK))
    except OSError:
        pass
    return res


def run_action(pointdir: str) -> str:
    """resume (a checkpoint exists), overwrite (a run without checkpoint), or fresh."""
    from sphsim.io.checkpoint import latest_checkpoint
    if not os.path.exists(os.path.join(pointdir, "config.yaml")):
        return "fresh"
    return "resume" if latest_checkpoint(os.path.join(pointdir, "checkpoints")) is not None else "overwrite"


def _message(err: str, pointdir: str, code: int) -> str:
    lines = [ln.strip() for ln in (err or "").splitlines() if ln.strip()]
    if code != 0 and lines:
        errs = [ln for ln in lines if ln.startswith("error:")]
        return (errs[-1] if errs else lines[-1])[:1000]
    try:
        with open(os.path.join(pointdir, "log.txt")) as f:
            ll = [ln.strip() for ln in f if ln.strip()]
        # the outcome line ("reached t_end = ... after N steps; checkpoint ..."), not the
        # particle-update tally printed after it
        ll = [ln for ln in ll if not ln.startswith("particle updates")] or ll
        return ll[-1][:1000] if ll else ""
    except OSError:
        return lines[-1][:1000] if lines else ""


# ------------------------------------------------------------------------- metrics
def _half_mass_radius(pos, mass) -> float:
    import numpy as np
    if mass.size == 0 or mass.sum() <= 0:
        return float("nan")
    com = (mass[:, None] * pos).sum(axis=0) / mass.sum()
    r = np.sqrt(((pos - com) ** 2).sum(axis=1))
    o = np.argsort(r, kind="stable")
    cm = np.cumsum(mass[o])
    return float(r[o][np.searchsorted(cm, 0.5 * cm[-1])])


def _snapshot_metrics(path: str) -> dict:
    import h5py
    import numpy as np
    with h5py.File(path, "r") as f:
        t = float(np.asarray(f["Header"].attrs.get("Time", np.nan)).ravel()[0])
        g = f["PartType0"]
        pos = np.asarray(g["Coordinates"][...], dtype=float)
        m = np.asarray(g["Masses"][...], dtype=float)
        rho = np.asarray(g["Density"][...], dtype=float) if "Density" in g else np.zeros(0)
        if "PartType5" in f:
            pos = np.vstack([pos, f["PartType5"]["Coordinates"][...]])
            m = np.concatenate([m, f["PartType5"]["Masses"][...]])
    return {"rho_max": float(rho.max()) if rho.size else float("nan"), "r_half": _half_mass_radius(pos, m),
            "time": t}


def point_row(pointdir: str) -> dict:
    """Final time, steps, energy error, n_sink (diagnostics.csv) and scene metrics (first and
    last snapshot: max density, half-mass radius about the centre of mass, and their ratios)."""
    import glob
    import numpy as np
    row: dict = {}
    dpath = os.path.join(pointdir, "diagnostics.csv")
    if os.path.exists(dpath):
        try:
            from sphsim.io.diagnostics import read_diagnostics
            d = read_diagnostics(dpath)
            if d["step"].size:
                row.update(time=float(d["time"][-1]), steps=int(d["step"][-1]), n_sink=int(d["n_sink"][-1]),
                           wall_s=float(d["wall_s"][-1]))
                if "energy_error" in d:
                    row["energy_error"] = float(d["energy_error"][-1])
                else:
                    e0 = d["e_tot"][0]
                    row["energy_error"] = float(abs(d["e_tot"][-1] - e0) / abs(e0) if e0 else abs(d["e_tot"][-1]))
        except (OSError, KeyError, ValueError, IndexError):
            pass
    snaps = sorted(glob.glob(os.path.join(glob.escape(pointdir), "snapshots", "snapshot_*.hdf5")))
    if snaps:
        try:
            first, last = _snapshot_metrics(snaps[0]), _snapshot_metrics(snaps[-1])
            row["rho_max"], row["r_half"] = last["rho_max"], last["r_half"]
            row["snapshot_time"] = last.get("time")   # the metrics' moment (an exit 3 stops between snapshots)
            with np.errstate(all="ignore"):
                if first["rho_max"] > 0:
                    row["rho_max_ratio"] = last["rho_max"] / first["rho_max"]
                if first["r_half"] > 0:
                    row["r_half_ratio"] = last["r_half"] / first["r_half"]
        except (OSError, KeyError, ValueError):
            pass
    return row


# ------------------------------------------------------------------------- summary
def _fmt(v) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return "nan" if math.isnan(v) else f"{v:.6g}"
    return str(v)


def write_summary(path: str, keys: list[str], points: list[Point]) -> None:
    cols = keys + FIXED_COLUMNS + METRIC_COLUMNS + TAIL_COLUMNS
    tmp = path + ".tmp"
    with open(tmp, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(cols)
        for p in points:
            vals = dict(p.values)
            w.writerow([vals[k] for k in keys] + [_fmt(p.row.get(c)) for c in cols[len(keys):]])
    os.replace(tmp, path)


def _num(s: str):
    if s == "":
        return None
    for conv in (int, float):
        try:
            return conv(s)
        except ValueError:
            pass
    if s in ("true", "True"):
        return True
    if s in ("false", "False"):
        return False
    return s


def read_summary(path: str) -> list[dict]:
    """Rows of a sweep's ``summary.csv`` (``path`` is the file or the sweep directory) as dicts in
    column order; numbers become int/float, empty cells None.  The swept keys are the columns
    before ``status`` (see :func:`swept_keys`)."""
    if os.path.isdir(path):
        path = os.path.join(path, "summary.csv")
    with open(path, newline="") as f:
        r = csv.DictReader(f)
        return [{k: (v if k in ("status", "message") else _num(v)) for k, v in row.items()} for row in r]


def swept_keys(path: str) -> list[str]:
    """The grid keys of a sweep (summary.csv columns before ``status``), in order."""
    if os.path.isdir(path):
        path = os.path.join(path, "summary.csv")
    with open(path, newline="") as f:
        head = next(csv.reader(f))
    return head[:head.index("status")] if "status" in head else []


def is_sweep_dir(path: str) -> bool:
    return os.path.isdir(path) and os.path.exists(os.path.join(path, "summary.csv"))


# ------------------------------------------------------------------------- planning
def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:  # a zombie is not alive
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"
    except OSError:
        return True


def _stop_local_runs(points) -> int:
    """Ask the runs of ``points`` that this host started to stop now, not when Dask has shut
    their workers down (3.4 s measured for two workers): SIGUSR1, which the run's
    parent-death handler (``_child``) turns into a single SIGINT, so the run writes a
    checkpoint and exits 130, and the worker's death later adds no second SIGINT.
    Returns the number of runs signalled."""
    sig = getattr(signal, "SIGUSR1", None)
    if sig is None:
        return 0
    host, n = socket.gethostname(), 0
    for p in points:
        lk = _read_json(os.path.join(p.dir, LOCK))
        if not lk or lk.get("host") != host:
            continue
        pid = int(lk.get("pid", -1))
        if pid > 0 and _pid_alive(pid):
            try:
                os.kill(pid, sig)
                n += 1
            except OSError:
                pass
    return n


def _wait_for_lock(pointdir: str, echo=None, timeout: float = 300.0) -> None:
    """A run still alive in POINTDIR (left by a killed sweep or a dead worker, same host): ask it
    to stop (SIGINT: it checkpoints) and wait for it; a stale lock is removed."""
    lk = _read_json(os.path.join(pointdir, LOCK))
    name = os.path.basename(pointdir)
    if not lk:
        return
    if lk.get("host") != socket.gethostname():
        if echo:
            echo(f"warning: {name}: lock from host {lk.get('host')} (pid {lk.get('pid')}); assuming it is stale")
        return
    pid = int(lk.get("pid", -1))
    if pid > 0 and _pid_alive(pid):
        if echo:
            echo(f"{name}: waiting for a run left by an earlier sweep (pid {pid}) to stop")
        t0, asked = time.time(), False
        while _pid_alive(pid) and time.time() - t0 < timeout:
            if not asked and time.time() - t0 > 10:  # an orphan normally stops by itself (PDEATHSIG)
                asked = True
                try:
                    os.kill(pid, signal.SIGINT)  # it writes a checkpoint and exits 130
                except OSError:
                    pass
            time.sleep(0.2)
    try:
        os.remove(os.path.join(pointdir, LOCK))
    except OSError:
        pass


def plan(config: str, grid, zips, sets, out: Optional[str]):
    """Validate the sweep and every point; decide per point: skip / resume / overwrite / fresh."""
    from sphsim.config import ConfigError, load_config, parse_set, unused_key
    keys, pts = expand_grid(grid, zips)
    base = load_config(config, sets)
    check_keys(base, keys, list(_flatten(parse_set(sets))))
    out = os.path.abspath(out or os.path.join("sweeps", os.path.splitext(os.path.basename(config))[0]))
    points = []
    for values in pts:
        p = Point(values=values)
        p.name = point_name(values)
        p.dir = os.path.join(out, p.name)
        try:
            cfg = load_config(config, list(sets or []) + p.sets)
            p.t_end = float(cfg["time"]["t_end"])
            p.cfg = cfg
        except ConfigError as e:
            p.error = " ".join(str(e).split())
            p.action = "invalid"
            p.row = {"status": "failed", "message": p.error}
        points.append(p)
    if points and all(p.action == "invalid" for p in points):
        # (e.g. a section swept with scalar values, physics.external_potential=1,2): nothing
        # would run, so refuse before a cluster starts; the grid values reach the config as
        # --set items, so name them as the sweep's
        msg = points[0].error
        for k in keys:
            msg = msg.replace(f"key '{k}' in --set", f"swept key '{k}'").replace(f"--set {k}.", f"--grid {k}.")
        raise ConfigError(f"no point of the sweep is a valid run; at {points[0].name}: {msg}")
    # a swept key that no point reads makes every point the same run
    cfgs = [p.cfg for p in points if p.action != "invalid"]
    from sphsim.config import dump_yaml
    seen: dict = {}
    for p in points:
        if p.cfg is not None:
            y = dump_yaml(p.cfg)
            if y in seen:
                raise ConfigError(f"grid points {seen[y]} and {p.name} are the same run (equal values written two "
                                  f"ways, e.g. 0.1 and 1e-1): give each value once")
            seen[y] = p.name
    zipped = set()
    for item in zips or []:
        zipped.add(item.split("=", 1)[0].strip())
    for k in keys:
        if k in zipped and len(zipped) > 1:
            continue   # varies together with other keys: the points differ if any of those is read
        why = [unused_key(k, c) for c in cfgs]
        if cfgs and all(why):
            raise ConfigError(f"--grid/--zip {k}: {why[0]}, so every point would be the same run; sweep a "
                              f"key the scene uses")
    names = [p.name for p in points]
    if len(set(names)) != len(names):
        raise ConfigError("two grid points map to the same directory name; use values that differ in "
                          "letters, digits or . + - (other characters become '_')")
    return keys, points, out


def decide(p: Point) -> None:
    """skip (finished or unphysical at this t_end), resume, overwrite or fresh. A point
    directory holding a run of another config (a physics --set changed between reruns) is bad
    input: its results would be reported as this grid's."""
    if p.action == "invalid":
        return
    from sphsim.config import ConfigError, fill_legacy, resume_mismatch
    done = _read_json(os.path.join(p.dir, DONE))
    cpath = os.path.join(p.dir, "config.yaml")
    has_cfg = os.path.exists(cpath)
    if has_cfg and p.cfg is not None:
        try:
            with open(cpath) as f:
                old = yaml.safe_load(f) or {}
        except (OSError, yaml.YAMLError):
            old = None
        key = None
        if isinstance(old, dict):
            import copy
            new = copy.deepcopy(p.cfg)
            fill_legacy(old, new)   # a point that predates a key continues as it started (as --resume does)
            key = resume_mismatch(old, new)
        if key is not None:
            def get(d, k):
                for part in k.split("."):
                    d = d.get(part) if isinstance(d, dict) else None
                return d
            raise ConfigError(f"point {p.name} in '{os.path.dirname(p.dir)}' was run with {key} = {get(old, key)!r}, "
                              f"this sweep asks for {get(p.cfg, key)!r}: its results are not this grid's. Use "
                              f"another --out, or remove '{p.dir}' to run it again")
    code = done.get("exit_code") if done else None
    reached = False   # the run got to this t_end (or beyond it, after t_end was lowered)
    if code in (0, 3):
        row = point_row(p.dir)
        reached = row.get("time") is not None and row["time"] >= p.t_end * (1 - 1e-9) - 1e-300
    # finished: at t_end (not a --max-steps stop); unphysical: stopped before this same t_end,
    # or already past it
    if done and has_cfg and ((code == 0 and reached) or (code == 3 and (done.get("t_end") == p.t_end or reached))):
        p.action = "skip"
        p.row = {"status": STATUS[done["exit_code"]], "message": done.get("message", "")}
        p.row.update(point_row(p.dir))
    else:
        p.action = run_action(p.dir)   # (a --max-steps dry run resumes to t_end)
    if p.action != "skip":
        p.row = {"status": "pending"}


def _status(code: int) -> str:
    return STATUS.get(code, "failed")


# ------------------------------------------------------------------------- the command
def sweep_cmd(
        config: str = typer.Argument(..., help="scenario YAML file, e.g. configs/protostar.yaml"),
        grid: Optional[List[str]] = typer.Option(None, "--grid", help="KEY=V1,V2,... one axis of the grid (repeatable; Cartesian product)"),
        zip_: Optional[List[str]] = typer.Option(None, "--zip", help="KEY=V1,V2,... keys that vary together (repeatable; equal lengths; one more axis)"),
        set_: Optional[List[str]] = typer.Option(None, "--set", help="override KEY=VALUE for every point"),
        out: Optional[str] = typer.Option(None, "--out", help="sweep directory (default sweeps/<config stem>)"),
        workers: Optional[int] = typer.Option(None, "--workers", help="LocalCluster worker processes (default: cores / threads-per-run)"),
        threads_per_run: int = typer.Option(1, "--threads-per-run", help="NUMBA_NUM_THREADS of each run"),
        scheduler: Optional[str] = typer.Option(None, "--scheduler", help="address of an existing Dask scheduler, e.g. tcp://host:8786"),
        max_steps: Optional[int] = typer.Option(None, "--max-steps", help="pass --max-steps N to every run"),
        quiet: bool = typer.Option(False, "--quiet", help="no progress bar; one line per point")):
    """Parameter sweep: one run per grid point on a Dask cluster; writes DIR/summary.csv.

    Exit 0 when every point finished or stopped unphysical (exit 3 of its run), 1 when some
    point failed, 2 for bad sweep options or config, 130 when interrupted (rerun to continue).
    """
    from sphsim.config import ConfigError

    def fail(msg):
        typer.echo(f"error: {msg}", err=True)
        raise typer.Exit(2)

    if threads_per_run < 1:
        fail("--threads-per-run must be >= 1")
    if workers is not None and workers < 1:
        fail("--workers must be >= 1")
    if max_steps is not None and max_steps < 0:
        fail("--max-steps must be >= 0")
    try:
        keys, points, outdir = plan(config, grid, zip_, set_, out)
    except ConfigError as e:
        fail(str(e))
    if any(os.path.exists(os.path.join(outdir, f)) for f in ("diagnostics.csv", "checkpoints", "snapshots")):
        fail(f"sweep directory '{outdir}' holds a run (diagnostics.csv, snapshots/, checkpoints/), not a sweep; "
             f"choose another --out")
    try:
        os.makedirs(outdir, exist_ok=True)
        lock_dir(outdir)
        logf = open(os.path.join(outdir, "sweep.log"), "a")
    except OSError as e:
        fail(f"sweep directory '{outdir}' cannot be created or written ('{e.filename or outdir}': "
             f"{e.strerror or e}); choose another --out")
    except ConfigError as e:
        fail(str(e))
    try:
        _sweep(config, keys, points, outdir, logf, set_, workers, threads_per_run, scheduler, max_steps, quiet)
    except ConfigError as e:
        fail(str(e))
    except OSError as e:
        fail(f"sweep directory '{outdir}': cannot write '{e.filename or outdir}' ({e.strerror or e}); the points "
             f"already run are kept: free the space or fix the permissions and rerun the same command")
    finally:
        unlock_dir(outdir)


SWEEP_LOCK = ".sweep_running"


def lock_dir(outdir: str) -> None:
    """One sweep at a time in a directory: a second one would stop the first one's runs and
    both would rewrite summary.csv. A lock left by a sweep that died (its pid gone, same host)
    is taken over."""
    from sphsim.config import ConfigError
    path = os.path.join(outdir, SWEEP_LOCK)
    me = {"host": socket.gethostname(), "pid": os.getpid()}
    for _ in range(2):
        try:   # created exclusively: two sweeps starting at once cannot both take it
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            lk = _read_json(path) or {}
            pid = int(lk.get("pid", -1))
            if lk.get("host") not in (None, me["host"]):
                raise ConfigError(f"a sweep on host {lk['host']} (pid {pid}) holds '{outdir}' ({SWEEP_LOCK}): wait "
                                  f"for it; if it is no longer running, delete {path} and rerun")
            if pid != os.getpid() and pid > 0 and _pid_alive(pid):
                raise ConfigError(f"another sweep (pid {pid}) is running in '{outdir}': wait for it, or stop it "
                                  f"(Ctrl-C or kill {pid}; its runs checkpoint) and rerun")
            try:   # left by a sweep that died: take it over
                os.remove(path)
            except OSError:
                pass
            continue
        with os.fdopen(fd, "w") as f:
            json.dump(me, f)
        return
    raise ConfigError(f"cannot take the sweep lock {path}: another sweep is starting in '{outdir}'; rerun")


def unlock_dir(outdir: str) -> None:
    path = os.path.join(outdir, SWEEP_LOCK)
    lk = _read_json(path)
    if lk and int(lk.get("pid", -1)) == os.getpid():
        try:
            os.remove(path)
        except OSError:
            pass


def _sweep(config, keys, points, outdir, logf, set_, workers, threads_per_run, scheduler, max_steps, quiet):
    config_abs = os.path.abspath(config)
    summary = os.path.join(outdir, "summary.csv")

    def echo(msg, console=None):
        logf.write(time.strftime("%Y-%m-%d %H:%M:%S ") + msg + "\n")
        logf.flush()
        (console.print(msg, markup=False, highlight=False) if console is not None else typer.echo(msg))

    echo(f"sweep {config} -> {outdir}: {len(points)} points over {', '.join(keys)}")
    for p in points:
        if p.action == "invalid":
            echo(f"failed {p.name}: {p.error}")
            continue
        _wait_for_lock(p.dir, echo)
        decide(p)
        if p.action == "skip":
            echo(f"skip {p.name}: already {p.row['status']}")
    todo = [p for p in points if p.action in ("fresh", "resume", "overwrite")]
    names = {p.name for p in points}
    others = sorted(d for d in os.listdir(outdir) if d not in names
                    and os.path.exists(os.path.join(outdir, d, "config.yaml")))
    if others:
        echo(f"note: {len(others)} point director{'y' if len(others) == 1 else 'ies'} in {outdir} from another grid "
             f"(e.g. {others[0]}) are kept but not in this summary.csv")
    write_summary(summary, keys, points)
    interrupted = False
    if todo:
        interrupted = _execute(todo, points, keys, summary, config_abs, set_ or [], workers, threads_per_run,
                               scheduler, max_steps, quiet, echo)
    for p in points:
        if p.row.get("status") == "interrupted":  # what the run got to before it stopped
            p.row.update(point_row(p.dir))
    write_summary(summary, keys, points)
    counts: dict = {}
    for p in points:
        counts[p.row.get("status")] = counts.get(p.row.get("status"), 0) + 1
    echo("summary " + summary + ": " + ", ".join(f"{v} {k}" for k, v in counts.items()))
    logf.close()
    if interrupted:
        typer.echo("interrupted: rerun the same command to continue (finished points are skipped)", err=True)
        raise typer.Exit(130)
    raise typer.Exit(1 if counts.get("failed") or counts.get("pending") or counts.get("interrupted") else 0)


def _execute(todo, points, keys, summary, config_abs, sets, workers, threads, scheduler, max_steps, quiet, echo) -> bool:
    """Submit the points to Dask, collect them as they finish; True if interrupted."""
    import logging
    from distributed import Client, LocalCluster, as_completed
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    def on_term(signum, frame):
        raise KeyboardInterrupt
    try:
        old_term = signal.signal(signal.SIGTERM, on_term)
    except ValueError:
        old_term = None
    cluster = client = None
    interrupted = False
    console = Console(stderr=True)
    show = not quiet and console.is_terminal
    prog = Progress(TextColumn("sweep"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                    TextColumn("{task.description}"), console=console, disable=not show)
    try:
        if scheduler:
            try:
                client = Client(scheduler, timeout="30s")
            except (OSError, ValueError, TimeoutError) as e:
                # (an unknown scheme is a ValueError; a scheduler that does not answer an
                # OSError, which must not read as a disk error)
                from sphsim.config import ConfigError
                raise ConfigError(f"--scheduler {scheduler}: cannot connect ({str(e).splitlines()[0] if str(e) else type(e).__name__}); "
                                  f"give the address of a running Dask scheduler, e.g. tcp://host:8786, or leave "
                                  f"--scheduler out for a local cluster. No point was run") from e
            echo(f"{len(todo)} points on scheduler {scheduler} ({threads} thread(s) per run)")
        else:
            n = workers or max(1, (os.cpu_count() or 1) // threads)
            n = min(n, len(todo))
            logging.getLogger("distributed").setLevel(logging.ERROR)
            # the worker processes start with SIGINT ignored (inherited): a terminal's Ctrl-C
            # reaches the whole process group, and the sweep itself stops the runs in order
            # (each checkpoints); the workers would only print KeyboardInterrupt tracebacks
            try:
                old_int = signal.signal(signal.SIGINT, signal.SIG_IGN)
            except ValueError:
                old_int = None
            try:
                cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None,
                                       silence_logs=logging.ERROR)
            finally:
                if old_int is not None:
                    signal.signal(signal.SIGINT, old_int)
            client = Client(cluster)
            echo(f"{len(todo)} point{'s' if len(todo) != 1 else ''} on a LocalCluster of {n} worker{'s' if n != 1 else ''} "
                 f"({threads} thread(s) per run)")
        futs = {}
        for p in todo:
            if p.action != "fresh":
                echo(f"{'resume' if p.action == 'resume' else 'restart'} {p.name}")
            f = client.submit(run_point, config_abs, p.dir, list(sets) + p.sets, p.action, threads, p.t_end,
                              max_steps, os.getcwd(), pure=False, key=f"sweep-{p.name}-{os.getpid()}-{time.time_ns()}")
            futs[f] = p
        prog.start()
        task = prog.add_task("", total=len(points), completed=len(points) - len(todo))
        done = len(points) - len(todo)
        for f in as_completed(list(futs)):
            p = futs[f]
            try:
                res = f.result()
                p.row = {"status": _status(res["exit_code"]), "message": res["message"]}
                p.row.update(point_row(p.dir))
                p.row.setdefault("wall_s", res["elapsed_s"])
                if (res["exit_code"] == 0 and p.row.get("time") is not None
                        and p.row["time"] < p.t_end * (1 - 1e-9)):
                    p.row["status"] = "stopped"   # --max-steps: a rerun without it goes on to t_end
                    p.row["message"] = f"stopped at --max-steps before t_end = {p.t_end:g}; rerun to continue"
            except Exception as e:  # the task itself failed (worker died, ...): contained
                p.row = {"status": "failed", "message": f"{type(e).__name__}: {e}"[:1000]}
            done += 1
            r = p.row
            echo(f"[{done}/{len(points)}] {p.name}: {r['status']} t={_fmt(r.get('time'))} steps={_fmt(r.get('steps'))} "
                 f"wall={_fmt(r.get('wall_s'))}s" + ("" if r["status"] == "finished" else f" -- {r['message']}"),
                 console if show else None)
            prog.update(task, completed=done, description=p.name)
            write_summary(summary, keys, points)
    except KeyboardInterrupt:
        interrupted = True
        n_stop = _stop_local_runs(todo)
        if scheduler:
            echo(f"interrupted: {n_stop} run(s) on this host asked to stop (they write a checkpoint and exit); runs "
                 f"on other hosts of the scheduler go on to their end: rerun the same command to collect them")
        else:
            echo("interrupted: stopping the workers (runs write a checkpoint and exit)")
        for p in todo:
            if p.row.get("status") == "pending":
                p.row = {"status": "interrupted", "message": "sweep interrupted; rerun to resume"}
    finally:
        prog.stop()
        try:
            if client is not None:
                client.close(timeout=10)
            if cluster is not None:
                cluster.close(timeout=10)
        except Exception:
            pass
        if old_term is not None:
            signal.signal(signal.SIGTERM, old_term)
    return interrupted
