# Evrard (1988) adiabatic collapse of a cold rho ~ 1/r gas sphere (code units, G = M = R = 1).
# E_tot(t=0) = -2/3 + 0.05 = -0.6167; the accretion shock is at r ~ 0.136 at t = 0.8.
scenario: evrard                 # generator sphsim/scenarios/evrard.py
dimensions: 3                    # 3D (octree)
units: code                      # G = 1, all cgs factors 1
initial_conditions:
  n_particles: 10000             # gas particles (1e5 for the validation run)
  seed: 1                        # same seed -> bitwise identical particles
  mass: 1.0                      # total mass M
  radius: 1.0                    # radius R
  internal_energy: 0.05          # specific internal energy u of every particle
  placement: close_packed        # hcp lattice ball, stretch-mapped to rho ~ 1/r
physics:
  gravity:
    enabled: true                # self-gravity on
    method: tree                 # Barnes-Hut tree
    theta: 0.7                   # opening angle
    softening: 0.01              # Plummer-equivalent softening (R = 1)
  hydro:
    enabled: true                # SPH on
    kernel: cubic_spline         # M4 kernel
    n_neighbours: 50             # neighbours within the support radius
  eos:
    type: adiabatic              # P = (gamma - 1) rho u, u evolved
    gamma: 1.6667                # monatomic gas
  viscosity:
    alpha: 1.0                   # artificial viscosity alpha
    beta: 2.0                    # artificial viscosity beta
    switch: balsara              # shear limiter
  sinks:
    enabled: false               # no sinks in this test
  external_potential: null       # no external potential
integrator:
  courant: 0.3                   # dt <= 0.3 h / v_signal
time:
  t_end: 3.0                     # ~ 3 free-fall times: collapse, bounce, virialisation
output:
  snapshot_dt: 0.1               # snapshot interval (t = 0.8 is on the grid)
