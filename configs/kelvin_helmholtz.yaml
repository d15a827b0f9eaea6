# 2D Kelvin-Helmholtz instability (code units, hydro only), McNally et al. (2012) set-up
# in the periodic unit square [-0.5, 0.5]^2; the seeded mode e-folds in 0.35 (linear theory,
# sphsim.analytic.kelvin_helmholtz; docs/validation/README.md).
scenario: kelvin_helmholtz       # generator sphsim/scenarios/kelvin_helmholtz.py
dimensions: 2                    # 2D (quadtree)
units: code                      # dimensionless
domain:
  periodic: true                 # periodic in x and y
  box_size: null                 # the generator's box (1, 1)
initial_conditions:
  n_particles: 16384             # target count (hexagonal lattice, rounded)
  seed: 1                        # same seed -> identical particles
  rho_1: 1.0                     # outer layers' density
  rho_2: 2.0                     # central strip's density
  v_1: 0.5                       # outer layers' x velocity
  v_2: -0.5                      # central strip's x velocity
  pressure: 2.5                  # uniform pressure
  gamma: 1.6667                  # must match physics.eos.gamma
  ramp_width: 0.025              # shear-layer smoothing L
  perturbation: 0.01             # vy = 0.01 sin(4 pi x)
  placement: close_packed        # hexagonal lattice stretched in y
physics:
  gravity:
    enabled: false               # no gravity (periodic)
  hydro:
    enabled: true                # SPH
    kernel: wendland_c2          # no pairing instability at high neighbour numbers
    n_neighbours: 40             # 2D neighbours within the support radius (40: follows linear theory; 20 lags, docs/validation)
  eos:
    type: adiabatic              # ideal gas
    gamma: 1.6667                # 5/3
  viscosity:
    alpha: 1.0                   # initial alpha
    beta: 2.0                    # viscosity beta
    switch: balsara              # suppress viscosity in the shear flow
    time_dependent: true         # Morris & Monaghan alpha: low viscosity away from shocks
    alpha_min: 0.1               # floor
    alpha_max: 1.0               # ceiling
    conductivity: 1.0            # artificial conductivity across the contact (Price 2008)
  sinks:
    enabled: false               # none
  external_potential: null       # none (periodic)
integrator:
  courant: 0.3                   # Courant factor
time:
  t_end: 2.0                     # linear phase to t ~ 0.8, rolls well developed by 2
output:
  snapshot_dt: 0.05              # snapshot interval
