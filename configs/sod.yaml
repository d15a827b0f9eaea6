# Sod shock tube (code units, hydro only), periodic box [-1,1] x [-0.07,0.07]^2.
# Compare at t = 0.2 with the exact Riemann solution in |x| < 0.5 (sphsim.analytic).
scenario: sod                    # generator sphsim/scenarios/sod.py
dimensions: 3                    # 3D tube with a thin cross-section
units: code                      # dimensionless
domain:
  periodic: true                 # periodic in x, y, z (second interface at the box edge)
  box_size: null                 # take the generator's box (2, 0.14, 0.14)
initial_conditions:
  n_particles: 22050             # target count (cubic lattice: 9 k^3 / cross_section; k = 7 here)
  seed: 1                        # same seed -> identical particles
  rho_left: 1.0                  # density, x < 0
  P_left: 1.0                    # pressure, x < 0
  rho_right: 0.125               # density, x > 0
  P_right: 0.1                   # pressure, x > 0
  gamma: 1.6667                  # must match physics.eos.gamma
  tube_length: 2.0               # periodic length along x
  cross_section: 0.14            # side of the periodic cross-section (right-side H = 0.44 W < W/2)
  placement: cubic               # cubic lattices, spacing ratio 2, equal masses
physics:
  gravity:
    enabled: false               # no gravity (periodic)
  hydro:
    enabled: true                # SPH
    kernel: cubic_spline         # M4 kernel
    n_neighbours: 120            # the rarefaction stretches the lattice 2x along x: with 50 the kernel
                                 # spans only 1.4 x-spacings there and the star state is 15% off
                                 # at every resolution (docs/validation/README.md)
  eos:
    type: adiabatic              # ideal gas
    gamma: 1.6667                # 5/3
  viscosity:
    alpha: 1.0                   # shock capturing
    beta: 2.0                    # shock capturing
    switch: none                 # no shear in a tube
    conductivity: 0.0            # artificial conductivity off (try 1.0 to smooth the contact)
  sinks:
    enabled: false               # none
  external_potential: null       # must be null with periodic boxes
integrator:
  courant: 0.3                   # Courant factor
time:
  t_end: 0.2                     # standard comparison time
output:
  snapshot_dt: 0.05              # snapshot interval
