# Front door: a rotating 1 Msun cloud core collapses into a protostar (sink) with a disk.
# Small and fast (4000 particles, 2 cores, under a minute once compiled); protostar_hires.yaml
# is the research-size version.  Derived numbers for these keys: rho0 = 2.39e-10 msun/au^3
# (1.4e-16 g/cm^3), free-fall time t_ff = 5590 yr, isothermal sound speed
# c_s = sqrt((2/5) alpha G M / R) = 0.0628 au/yr (0.30 km/s); the outermost equatorial gas
# has the centrifugal radius 3 beta R = 360 au.
scenario: protostar              # generator sphsim/scenarios/protostar.py
dimensions: 3                    # 3D (octree)
units: {length: au, mass: msun, time: yr}   # G = 39.48 au^3 / (msun yr^2)
initial_conditions:
  n_particles: 4000              # gas particles (the demo: 17-55 s on 2 cores once compiled; hires: 1e5)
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
    softening: 10.0              # Plummer-equivalent softening [au]
    adaptive_softening: true     # gas softened by max(softening, H/2.8), with the energy-conserving term (Price & Monaghan 2007)
  hydro:
    enabled: true                # SPH
    kernel: cubic_spline         # M4 kernel
    n_neighbours: 50             # neighbours within the support radius
  eos:
    type: barotropic             # P = c_s^2 rho [1 + (rho/rho_crit)^(gamma-1)]
    cs: 0.0628307                # isothermal sound speed [au/yr] from alpha_therm (above)
    rho_crit: 1.6837e-6          # 1e-12 g/cm^3 in msun/au^3: gas stiffens above it (high, so the
                                 # collapse stays isothermal until the sink forms: at 6000
                                 # particles a 1e-14 g/cm^3 first core is pressure supported
                                 # and fails the sink energy checks; see docs/scenarios.md)
    gamma: 1.4                   # stiff index above rho_crit (H2, first core)
  viscosity:
    alpha: 1.0                   # artificial viscosity alpha
    beta: 2.0                    # artificial viscosity beta
    switch: balsara              # limits viscous angular-momentum transport in the disk
  sinks:
    enabled: true                # the protostar forms as a sink
    density_threshold: 1.6837e-7 # 1e-13 g/cm^3 in msun/au^3 (0.1 rho_crit: collapsing isothermal gas)
    accretion_radius: 50.0       # [au]; the disk extends from here to ~ 360 au
    strict: false                # accrete every particle entering the radius
    merge: true                  # merge sinks that overlap and are bound
    check_bound: true            # Bate et al. (1995) creation tests
  external_potential: null       # none
integrator:
  courant: 0.3                   # dt <= 0.3 h / v_signal
  eta_accel: 0.05                # dt <= sqrt(0.05 h / |a|)
  timesteps: individual          # power-of-two block steps: 2.8x fewer updates than global (docs/performance.md)
time:
  t_end: 12000.0                 # ~ 2.1 t_ff [yr]: collapse, sink, disk assembled
output:
  snapshot_dt: 500.0             # snapshot interval [yr]
