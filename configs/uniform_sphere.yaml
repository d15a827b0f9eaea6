# Cold uniform sphere in free fall (code units, G = M = R = 1): pressure-free collapse test.
# Every shell reaches the centre at t_ff = pi/(2 sqrt 2) = 1.1107; compare r(t) with
# r0 cos^2(zeta), zeta + sin(2 zeta)/2 = (pi/2) t / t_ff (stop before t_ff).
scenario: uniform_sphere         # generator sphsim/scenarios/uniform_sphere.py
dimensions: 3                    # 3D (octree)
units: code                      # G = 1
initial_conditions:
  n_particles: 10000             # particles
  seed: 1                        # same seed -> identical particles
  mass: 1.0                      # total mass
  radius: 1.0                    # radius
  internal_energy: 0.0           # cold: free fall
  placement: shells              # concentric Fibonacci shells: the surface falls with the rest
physics:
  gravity:
    enabled: true                # self-gravity
    method: tree                 # Barnes-Hut tree
    theta: 0.5                   # accurate forces
    softening: 0.01              # Plummer-equivalent softening
  hydro:
    enabled: false               # pressure-free (pure gravity)
    kernel: cubic_spline         # (unused with hydro off)
    n_neighbours: 50             # (unused with hydro off)
  eos:
    type: adiabatic              # (unused with hydro off)
    gamma: 1.6667                # (unused with hydro off)
  viscosity:
    alpha: 1.0                   # (unused with hydro off)
    beta: 2.0                    # (unused with hydro off)
    switch: balsara              # (unused with hydro off)
  sinks:
    enabled: false               # no sinks
  external_potential: null       # none
integrator:
  courant: 0.3                   # Courant factor
  eta_accel: 0.02                # tighter acceleration criterion near the end of the collapse
time:
  t_end: 1.0                     # 0.9 t_ff: radii have shrunk to 0.35 of their start (analytic)
output:
  snapshot_dt: 0.1               # snapshot interval
