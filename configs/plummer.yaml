# Plummer sphere in virial equilibrium, gravity only (code units, G = M = a = 1).
# Should stay in equilibrium: 2 E_kin / |E_pot| ~ 1, Lagrangian radii constant.
scenario: plummer                # generator sphsim/scenarios/plummer.py
dimensions: 3                    # 3D (octree)
units: code                      # G = 1
initial_conditions:
  n_particles: 10000             # bodies
  seed: 1                        # same seed -> identical bodies
  mass: 1.0                      # total mass M
  scale_radius: 1.0              # Plummer radius a
  r_max: 10.0                    # truncation radius (in a)
physics:
  gravity:
    enabled: true                # self-gravity
    method: tree                 # Barnes-Hut tree
    theta: 0.7                   # opening angle
    softening: 0.02              # Plummer-equivalent softening (~ a N^(-1/3) / 2)
  hydro:
    enabled: false               # collisionless: no SPH
    kernel: cubic_spline         # (unused)
    n_neighbours: 50             # (used only for the initial h guess)
  eos:
    type: adiabatic              # (unused with hydro off)
    gamma: 1.6667                # (unused)
  viscosity:
    alpha: 1.0                   # (unused)
    beta: 2.0                    # (unused)
    switch: balsara              # (unused)
  sinks:
    enabled: false               # no sinks
  external_potential: null       # none
integrator:
  courant: 0.3                   # (no hydro signal speed)
  eta_accel: 0.05                # dt <= sqrt(eta h / |a|)
  dt_max: 0.01                   # cap on the step (crossing time ~ 2.5)
time:
  t_end: 10.0                    # ~ 4 crossing times
output:
  snapshot_dt: 0.5               # snapshot interval
