# Research-size protostar: 1e5 particles, smaller accretion radius (hours on many cores).
# Same cloud as protostar.yaml (see there for the derived numbers); thinner disk inner edge.
# Derived numbers for these keys: rho0 = 2.39e-10 msun/au^3
# (1.4e-16 g/cm^3), free-fall time t_ff = 5590 yr, isothermal sound speed
# c_s = sqrt((2/5) alpha G M / R) = 0.0628 au/yr (0.30 km/s); the outermost equatorial gas
# has the centrifugal radius 3 beta R = 360 au.
scenario: protostar              # generator sphsim/scenarios/protostar.py
dimensions: 3                    # 3D (octree)
units: {length: au, mass: msun, time: yr}   # G = 39.48 au^3 / (msun yr^2)
initial_conditions:
  n_particles: 100000            # gas particles
  seed: 1                        # same seed -> bitwise identical run
  mass: 1.0                      # cloud mass [msun]
  radius: 1000.0                 # cloud radius [au]
  alpha_therm: 0.25              # E_therm / |E_grav| (u; eos.cs below is derived from it)
  beta_rot: 0.12                 # E_rot / |E_grav|, solid-body rotation about z
  profile: uniform               # uniform sphere (or centrally_condensed)
  core_radius: 0.25              # (centrally_condensed only) r_core / radius
  perturbation_amplitude: 0.0    # no m = 2 seed: a single star
  placement: close_packed        # hcp lattice ball (no Poisson noise)
physics:
  gravity:
    enabled: true                # self-gravity
    method: tree                 # Barnes-Hut tree
    theta: 0.7                   # opening angle
    softening: 2.0               # Plummer-equivalent softening [au]
    adaptive_softening: true     # gas softened by max(softening, H/2.8), with the energy-conserving term (Price & Monaghan 2007)
  hydro:
    enabled: true                # SPH
    kernel: cubic_spline         # M4 kernel
    n_neighbours: 50             # neighbours within the support radius
  eos:
    type: barotropic             # P = c_s^2 rho [1 + (rho/rho_crit)^(gamma-1)]
    cs: 0.0628307                # isothermal sound speed [au/yr] from alpha_therm (above)
    rho_crit: 1.6837e-8          # 1e-14 g/cm^3 in msun/au^3: gas stiffens above it
    gamma: 1.4                   # stiff index above rho_crit (H2, first core)
  viscosity:
    alpha: 1.0                   # artificial viscosity alpha
    beta: 2.0                    # artificial viscosity beta
    switch: balsara              # limits viscous angular-momentum transport in the disk
  sinks:
    enabled: true                # the protostar forms as a sink
    density_threshold: 1.6837e-5 # 1e-11 g/cm^3 in msun/au^3
    accretion_radius: 10.0       # [au]; the disk extends from here to ~ 360 au
    strict: false                # accrete every particle entering the radius
    merge: true                  # merge sinks that overlap and are bound
    check_bound: true            # Bate et al. (1995) creation tests
  external_potential: null       # none
integrator:
  courant: 0.3                   # dt <= 0.3 h / v_signal
  eta_accel: 0.05                # dt <= sqrt(0.05 h / |a|)
  timesteps: individual          # block steps: the inner disk does not slow the cloud
time:
  t_end: 20000.0                 # ~ 3.6 t_ff [yr]: disk evolution after assembly
output:
  snapshot_dt: 100.0             # snapshot interval [yr]
