# n = 1 polytrope in hydrostatic equilibrium (code units, G = M = R = 1): a stability test.
# rho = (pi/4) sin(pi r)/(pi r); the star should stay put (central density within a few %).
scenario: polytrope              # generator sphsim/scenarios/polytrope.py
dimensions: 3                    # 3D (octree)
units: code                      # G = 1
initial_conditions:
  n_particles: 10000             # gas particles
  seed: 1                        # same seed -> identical particles
  mass: 1.0                      # total mass M
  radius: 1.0                    # radius R (K = 2 G R^2 / pi)
  placement: close_packed        # hcp ball stretch-mapped to the Lane-Emden profile
physics:
  gravity:
    enabled: true                # self-gravity balances pressure
    method: tree                 # Barnes-Hut tree
    theta: 0.5                   # accurate forces for an equilibrium test
    softening: 0.01              # Plummer-equivalent softening
  hydro:
    enabled: true                # SPH on
    kernel: cubic_spline         # M4 kernel
    n_neighbours: 50             # neighbours within the support radius
  eos:
    type: polytropic             # P = K rho^gamma
    K: 0.63662                   # 2/pi for R = 1
    gamma: 2.0                   # n = 1
  viscosity:
    alpha: 1.0                   # damps the lattice's settling oscillations
    beta: 2.0                    # artificial viscosity beta
    switch: balsara              # shear limiter
  sinks:
    enabled: false               # no sinks
  external_potential: null       # none
integrator:
  courant: 0.3                   # Courant factor
time:
  t_end: 5.0                     # ~ 5 dynamical times (t_dyn ~ 1)
output:
  snapshot_dt: 0.25              # snapshot interval
