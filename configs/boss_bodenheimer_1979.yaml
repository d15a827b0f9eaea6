# Boss & Bodenheimer (1979) original variant of the binary-fragmentation test: A = 0.5,
# 1 Msun uniform cloud, R = 5e16 cm = 3342 au, alpha 0.26, beta 0.16, rho0 (1 + 0.5 cos 2 phi).
# Derived (sphsim.scenarios.boss_bodenheimer.derived): rho0 = 6.394e-12 msun/au^3
# (3.8e-18 g/cm^3), c_s = 0.03505 au/yr (0.166 km/s), t_ff = sqrt(3 pi/(32 G rho0)) = 34159 yr.
# Outcome (measured, N = 8000, docs/scenarios.md): the m = 2 mode grows into a bar whose
# ends collapse at ~1.3 t_ff into two sinks (each with its own disk) that fall together from
# ~1200 to ~520 au by t_end = 1.5 t_ff, bound as fragments (sink + nearby gas), not yet as
# bare sinks; about a minute on 2 cores.
scenario: boss_bodenheimer       # generator sphsim/scenarios/boss_bodenheimer.py
dimensions: 3                    # 3D only
units: {length: au, mass: msun, time: yr}   # G = 39.48 au^3 / (msun yr^2)
initial_conditions:
  n_particles: 8000              # gas particles (enough for the A = 0.5 bar; 8e4 for convergence)
  seed: 1                        # same seed -> bitwise identical run
  mass: 1.0                      # cloud mass [msun]
  radius: null                   # null = 5e16 cm in au (3342.29)
  alpha_therm: 0.26              # E_therm / |E_grav|
  beta_rot: 0.16                 # E_rot / |E_grav|
  perturbation_amplitude: 0.5    # A of the m = 2 mode (0.1: the standard test, boss_bodenheimer.yaml)
  placement: close_packed        # hcp lattice ball, perturbed by azimuthal displacement
physics:
  gravity:
    enabled: true                # self-gravity
    method: tree                 # Barnes-Hut tree
    theta: 0.7                   # opening angle
    softening: 5.0               # Plummer-equivalent softening [au]
    adaptive_softening: true     # gas softened by max(softening, H/2.8), with the energy-conserving term (Price & Monaghan 2007)
  hydro:
    enabled: true                # SPH
    kernel: cubic_spline         # M4 kernel
    n_neighbours: 50             # neighbours within the support radius
  eos:
    type: barotropic             # isothermal below rho_crit, P ~ rho^1.4 above
    cs: 0.0350482                # isothermal sound speed [au/yr]
    rho_crit: 1.6837e-8          # 1e-14 g/cm^3 in msun/au^3
    gamma: 1.4                   # stiff index above rho_crit
  viscosity:
    alpha: 1.0                   # artificial viscosity alpha
    beta: 2.0                    # artificial viscosity beta
    switch: balsara              # shear limiter (the bar rotates)
  sinks:
    enabled: true                # fragments become sinks
    density_threshold: 1.6837e-7 # 1e-13 g/cm^3 = 10 rho_crit [msun/au^3]; 1e-11 was not reached by 1.3 t_ff at N = 8000
    accretion_radius: 20.0       # [au]
    strict: false                # accrete every particle inside the radius
    merge: false                 # keep the two fragments apart
    check_bound: true            # creation tests
  external_potential: null       # none
integrator:
  courant: 0.3                   # Courant factor
  eta_accel: 0.05                # acceleration criterion
  timesteps: individual          # block steps
time:
  t_end: 51238.0                 # 1.5 t_ff [yr]
output:
  snapshot_dt: 1707.9            # 0.05 t_ff [yr]
