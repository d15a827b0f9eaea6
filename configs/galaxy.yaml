# Gas spiralling into an early-stage galaxy: 1e10 Msun of cold gas in a sphere of 20 kpc,
# rotating at 0.6 of the circular speed, inside a static Hernquist dark-matter halo
# (1e12 Msun, a = 30 kpc: v_c(20 kpc) = 0.19 kpc/Myr = 186 km/s).  Lacking centrifugal
# support, the gas falls in, spins up and settles into a thin rotating disk with spiral arms.
scenario: galaxy                 # generator sphsim/scenarios/galaxy.py
dimensions: 3                    # 3D
units: {length: kpc, mass: msun, time: Myr}   # G = 4.50e-12 kpc^3 / (msun Myr^2)
initial_conditions:
  n_particles: 10000             # gas particles
  seed: 1                        # same seed -> bitwise identical run
  gas_mass: 1.0e10               # gas mass [msun]
  radius: 20.0                   # radius of the gas sphere [kpc]
  axis_ratio: 1.0                # 1 = sphere
  rotation_fraction: 0.6         # v_phi / v_circ: sub-centrifugal, spirals in
  sound_speed: 0.01              # [kpc/Myr] (9.8 km/s): cold, low pressure
  gamma: 1.6667                  # only converts sound_speed to u
  placement: close_packed        # hcp lattice ball
physics:
  gravity:
    enabled: true                # gas self-gravity (spiral arms, clumps)
    method: tree                 # Barnes-Hut tree
    theta: 0.7                   # opening angle
    softening: 0.2               # Plummer-equivalent softening [kpc]
    adaptive_softening: true     # gas softened by max(softening, H/2.8), with the energy-conserving term (Price & Monaghan 2007)
  hydro:
    enabled: true                # SPH
    kernel: cubic_spline         # M4 kernel
    n_neighbours: 50             # neighbours
  eos:
    type: isothermal             # gas held at 10^4 K-ish: low pressure
    cs: 0.01                     # [kpc/Myr], same as initial_conditions.sound_speed
  viscosity:
    alpha: 1.0                   # artificial viscosity alpha
    beta: 2.0                    # artificial viscosity beta
    switch: balsara              # limits viscosity in the rotating disk
  sinks:
    enabled: false               # no star formation
  external_potential:
    type: hernquist              # static dark-matter halo
    mass: 1.0e12                 # halo mass [msun]
    a: 30.0                      # Hernquist scale length [kpc]
integrator:
  courant: 0.3                   # Courant factor
  eta_accel: 0.05                # acceleration criterion
  timesteps: individual          # block steps
time:
  t_end: 1500.0                  # [Myr]: infall (~200 Myr) and a few disk orbits
output:
  snapshot_dt: 25.0              # snapshot interval [Myr]
