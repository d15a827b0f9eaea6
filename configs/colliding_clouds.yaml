# Binary star formation from colliding clouds: two centrally condensed 1 Msun clouds of
# radius 1000 au meet at 0.4 au/yr (1.9 km/s, Mach ~6) with an impact parameter of 500 au.
# Their dense cores collapse into two sinks at 4250-4500 yr, as they would without the
# collision (the same clouds 20000 au apart at rest do the same); the collision's shocked
# gas, having lost its share of the orbital energy, binds them: measured (N = 5000) a bound
# pair of sinks (0.93 + 0.93 Msun at 505 au, a = 418 au, e = 0.55 at t = 10000 yr;
# docs/scenarios.md). Uniform clouds (profile: uniform) instead make one sink with a disk.
# c_s = 0.0688 au/yr (E_therm/|E_grav| = 0.249 for this profile); contact after
# (2500 - 2000)/0.4 = 1250 yr; mean-density free-fall time 5590 yr.
scenario: colliding_clouds       # generator sphsim/scenarios/colliding_clouds.py
dimensions: 3                    # 3D
units: {length: au, mass: msun, time: yr}   # G = 39.48 au^3 / (msun yr^2)
initial_conditions:
  n_particles: 5000              # gas particles in both clouds (split by mass); ~3 CPU min
  seed: 1                        # same seed -> bitwise identical run
  mass_1: 1.0                    # cloud 1 mass [msun]
  mass_2: 1.0                    # cloud 2 mass [msun]
  radius_1: 1000.0               # cloud 1 radius [au]
  radius_2: 1000.0               # cloud 2 radius [au]
  separation: 2500.0             # initial centre distance along x [au]
  impact_parameter: 500.0        # centre offset along y [au]
  relative_velocity: 0.4         # closing speed [au/yr]
  alpha_therm: 0.248608          # E_therm/|E_grav| of cloud 1 (u; eos.cs = 0.0688 au/yr is derived from it)
  beta_rot: 0.0                  # no cloud spin
  profile: centrally_condensed   # rho ~ 1/(1 + (r/r_core)^2): dense cores that survive the shock
  core_radius: 0.25              # r_core / radius
  placement: close_packed        # hcp lattice balls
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
    n_neighbours: 50             # neighbours
  eos:
    type: barotropic             # isothermal, stiffening above rho_crit
    cs: 0.0688275                # isothermal sound speed [au/yr] (above)
    rho_crit: 1.6837e-8          # 1e-14 g/cm^3 in msun/au^3
    gamma: 1.4                   # stiff index
  viscosity:
    alpha: 1.0                   # shock capturing in the collision
    beta: 2.0                    # shock capturing
    switch: balsara              # shear limiter
  sinks:
    enabled: true                # fragments become sinks
    density_threshold: 1.6837e-6 # 1e-12 g/cm^3 in msun/au^3
    accretion_radius: 30.0       # [au]
    strict: false                # accrete every particle inside the radius
    merge: false                 # keep the binary components
    check_bound: true            # creation tests
  external_potential: null       # none
integrator:
  courant: 0.3                   # Courant factor
  eta_accel: 0.05                # acceleration criterion
  timesteps: individual          # block steps
time:
  t_end: 10000.0                 # [yr]: collision, slab collapse, binary
output:
  snapshot_dt: 250.0             # snapshot interval [yr]
