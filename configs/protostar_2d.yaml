# 2D protostar (the seed's quadtree view): a rotating 1 Msun gas disc of radius 1000 au
# collapses in its plane; measured (docs/scenarios.md): the collapsing ring fragments into
# several sinks (5 by 8000 yr, 0.68 Msun, bound pairs, measured before the adaptive-softening
# term of 2026-12-15) rather than one protostar + disk.
# In 2D "density" is surface density [msun/au^2]; Sigma0 = M / (pi R^2) = 3.2e-7 msun/au^2.
# c_s from alpha_therm with the 2D E_grav (direct pair sum of the particles, 3D gravity law):
# |E_grav| = 0.0329 msun au^2/yr^2 -> c_s = sqrt((2/3) alpha |E_grav| / M) = 0.0740 au/yr.
scenario: protostar              # generator sphsim/scenarios/protostar.py
dimensions: 2                    # 2D (quadtree), z = 0
units: {length: au, mass: msun, time: yr}   # G = 39.48 au^3 / (msun yr^2)
initial_conditions:
  n_particles: 5000              # gas particles
  seed: 1                        # same seed -> bitwise identical run
  mass: 1.0                      # cloud mass [msun]
  radius: 1000.0                 # cloud (disc) radius [au]
  alpha_therm: 0.25              # E_therm / |E_grav|
  beta_rot: 0.12                 # E_rot / |E_grav|, rotation about z
  profile: uniform               # uniform disc
  core_radius: 0.25              # (centrally_condensed only)
  perturbation_amplitude: 0.0    # no m = 2 seed
  placement: close_packed        # hexagonal lattice disc
physics:
  gravity:
    enabled: true                # self-gravity (1/r^2 law in the plane)
    method: tree                 # Barnes-Hut quadtree
    theta: 0.7                   # opening angle
    softening: 10.0              # Plummer-equivalent softening [au]
    adaptive_softening: true     # gas softened by max(softening, H/2.8), with the energy-conserving term (Price & Monaghan 2007)
  hydro:
    enabled: true                # SPH
    kernel: cubic_spline         # M4 kernel
    n_neighbours: 20             # 2D neighbours within the support radius
  eos:
    type: barotropic             # P = c_s^2 Sigma [1 + (Sigma/Sigma_crit)^(gamma-1)]
    cs: 0.0740427                # isothermal sound speed [au/yr] (above)
    rho_crit: 2.0e-3             # surface density where the gas stiffens (10x the sink threshold, as in
                                 # protostar.yaml: at 2e-5 the centre stalled at Sigma ~ 1.5e-4 and no sink formed)
    gamma: 1.4                   # stiff index
  viscosity:
    alpha: 1.0                   # artificial viscosity alpha
    beta: 2.0                    # artificial viscosity beta
    switch: balsara              # shear limiter
  sinks:
    enabled: true                # the protostar forms as a sink
    density_threshold: 2.0e-4    # surface density for sink creation (~ 600 Sigma0)
    accretion_radius: 50.0       # [au]
    strict: false                # accrete every particle inside the radius
    merge: true                  # merge overlapping bound sinks
    check_bound: true            # Bate et al. (1995) creation tests
  external_potential: null       # none
integrator:
  courant: 0.3                   # Courant factor
  eta_accel: 0.05                # acceleration criterion
  timesteps: individual          # block steps
time:
  t_end: 12000.0                 # [yr], ~ 2 t_ff
output:
  snapshot_dt: 500.0             # snapshot interval [yr]
