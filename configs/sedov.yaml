# Sedov-Taylor blast wave (code units, hydro only), periodic cube [-0.5, 0.5]^3.
# Shock radius r_s = 1.15 (E t^2 / rho)^(1/5): 0.35 at t = 0.05 (sphsim.analytic).
scenario: sedov                  # generator sphsim/scenarios/sedov.py
dimensions: 3                    # 3D
units: code                      # dimensionless
domain:
  periodic: true                 # periodic cube
  box_size: null                 # the generator's box (1, 1, 1)
initial_conditions:
  n_particles: 32768             # target count (close-packed lattice, rounded)
  seed: 1                        # same seed -> identical particles
  energy: 1.0                    # blast energy E
  density: 1.0                   # ambient density
  pressure: 1.0e-6               # ambient pressure
  gamma: 1.6667                  # must match physics.eos.gamma
  box_size: 1.0                  # cube side
  n_inject: 0                    # 0: spread E over n_neighbours particles
  placement: close_packed        # hcp lattice
physics:
  gravity:
    enabled: false               # no gravity (periodic)
  hydro:
    enabled: true                # SPH
    kernel: cubic_spline         # M4 kernel
    n_neighbours: 50             # neighbours
  eos:
    type: adiabatic              # ideal gas
    gamma: 1.6667                # 5/3
  viscosity:
    alpha: 1.0                   # shock capturing
    beta: 2.0                    # shock capturing
    switch: balsara              # shear limiter
  sinks:
    enabled: false               # none
  external_potential: null       # none (periodic)
integrator:
  courant: 0.2                   # a strong shock into cold gas: a smaller step
  timesteps: global              # global steps (individual steps need a limiter here)
time:
  t_end: 0.05                    # shock at r ~ 0.35, still inside the box
output:
  snapshot_dt: 0.005             # snapshot interval
