"""Force evaluation: wires the physics modules the config enables (and only those).

    tree build -> [density, h, grad-h]  -> EOS -> [hydro forces]   (physics.hydro.enabled)
               -> [tree or direct gravity, sinks <-> gas]          (physics.gravity.enabled)
               -> [external potential]                            (physics.external_potential)

A disabled module is never imported nor called: with gravity off there is no tree walk, with
hydro off no density loop (the tree is then built only if gravity needs it).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from sphsim.state import ParticleState, SinkState


@dataclass
class ForceStats:
    """Wall time per phase of the last evaluation(s), for `sphsim bench step`."""
    seconds: dict = field(default_factory=dict)
    calls: dict = field(default_factory=dict)

    def add(self, phase, dt):
        self.seconds[phase] = self.seconds.get(phase, 0.0) + dt
        self.calls[phase] = self.calls.get(phase, 0) + 1


# config keys of physics.external_potential -> parameter names of sphsim.physics.potentials
_POT_KEYS = {"M": "mass", "M_s": "mass", "a": "a", "r_s": "a", "rc": "a", "b": "b", "v0": "v0", "q": "q"}


def pack_potential(ext: dict, names) -> np.ndarray:
    return np.array([float(ext[_POT_KEYS[n]]) for n in names], dtype=np.float64)


def remap_rows(candidates, keep, n_old):
    """``(query, offsets, idx)`` gather rows over ``n_old`` particles -> the same rows over
    the survivors ``keep`` (ascending old indices): rows of removed queries and entries of
    removed particles dropped, the rest renumbered, order kept."""
    from sphsim.physics.tree import remap_csr
    q, offs, idx = candidates
    return remap_csr(np.ascontiguousarray(q, dtype=np.int64), np.ascontiguousarray(offs, dtype=np.int64),
                     np.ascontiguousarray(idx, dtype=np.int64), np.ascontiguousarray(keep, dtype=np.int64),
                     int(n_old))


class ForceCalculator:
    def __init__(self, cfg: dict, G: float, box: np.ndarray):
        ph = cfg["physics"]
        self.ndim = int(cfg["dimensions"])
        self.G = float(G)
        self.box = np.asarray(box, dtype=np.float64)
        self.gravity = ph["gravity"]["enabled"]
        self.hydro = ph["hydro"]["enabled"]
        self.gcfg = ph["gravity"]
        self.hcfg = ph["hydro"]
        self.ecfg = ph["eos"]
        self.vcfg = ph["viscosity"]
        self.ext = ph["external_potential"]
        self.stats = ForceStats()
        self.sink_soft_mode = ph["sinks"].get("gravity_softening", "newtonian")
        self.calls = {"gravity": 0, "hydro": 0, "density": 0, "tree": 0, "external": 0}
        if self.hydro:
            from sphsim.physics import eos, kernels
            self.kid = kernels.KERNELS[self.hcfg["kernel"]]
            self.eos_id = eos.EOS_TYPES[self.ecfg["type"]]
        if self.ext is not None:
            from sphsim.physics import potentials
            self.ext_id = potentials.kind_id(self.ext["type"])
            self.ext_params = pack_potential(self.ext, potentials.PARAMS[self.ext["type"]])
        self.pot_ext = None
        # (particle id, cap) of the first particle whose smoothing length reached half the
        # periodic period (density.PeriodicResolutionError); the engine stops after the step
        self.capped = None

    # ------------------------------------------------------------------------------
    def active_modules(self) -> list[str]:
        mods = []
        if self.gravity:
            mods.append(f"gravity ({self.gcfg['method']}, theta={self.gcfg['theta']}, "
                        f"multipole={self.gcfg['multipole']}, softening={self.gcfg['softening']})")
        if self.hydro:
            mods.append(f"hydro ({self.hcfg['kernel']}, {self.hcfg['n_neighbours']:g} neighbours, "
                        f"{self.hcfg['smoothing']} h, eos {self.ecfg['type']})")
        if self.ext is not None:
            mods.append(f"external potential ({self.ext['type']})")
        return mods

    def softening(self, gas: ParticleState) -> np.ndarray:
        eps = np.full(gas.n, float(self.gcfg["softening"]))
        if self.gcfg["adaptive_softening"] and self.hydro:
            # the spline softening reaches Newtonian at 2.8 eps: match it to the SPH support radius
            eps = np.maximum(eps, gas.h / 2.8)
        return eps

    def eos(self, gas: ParticleState) -> None:
        from sphsim.physics import eos
        e = self.ecfg
        gas.P, gas.cs = eos.compute_eos(gas.rho, gas.u, self.eos_id, e["K"], e["gamma"], e["cs"], e["rho_crit"])

    def thermal_specific(self, gas: ParticleState) -> np.ndarray:
        """Specific energy w that makes E = E_kin + E_pot + sum m w conserved: u for adiabatic
        gas, the compressional energy of a barotropic P(rho) otherwise
        (``eos.thermal_energy_u``; Price 2012 sec. 2.2)."""
        if not self.hydro:
            return np.zeros(gas.n)
        from sphsim.physics import eos
        e = self.ecfg
        if e["type"] == "adiabatic":
            return gas.u
        rho = np.maximum(gas.rho, 1e-300)
        return eos.thermal_energy_u(rho, gas.u, self.eos_id, e["K"], e["gamma"], e["cs"], e["rho_crit"])

    def thermal_specific_at(self, rho, u) -> np.ndarray:
        """``thermal_specific`` for given densities and energies (not a whole state)."""
        if not self.hydro:
            return np.zeros(np.shape(rho))
        if self.ecfg["type"] == "adiabatic":
            return np.asarray(u, dtype=np.float64)
        from sphsim.physics import eos
        e = self.ecfg
        return eos.thermal_energy_u(np.maximum(np.asarray(rho, dtype=np.float64), 1e-300),
                                    np.asarray(u, dtype=np.float64), self.eos_id, e["K"], e["gamma"], e["cs"],
                                    e["rho_crit"])

    def support_thermal_specific(self, gas: ParticleState) -> np.ndarray:
        """Thermal energy per unit mass that supports gas against collapse (sink creation
        checks): u for adiabatic gas, (3/2) P / rho otherwise (monatomic gas at the local
        temperature; Bate, Bonnell & Price 1995)."""
        if not self.hydro:
            return np.zeros(gas.n)
        if self.ecfg["type"] == "adiabatic":
            return gas.u
        return 1.5 * gas.P / np.maximum(gas.rho, 1e-300)

    def output_fields(self, gas: ParticleState):
        """``(h, rho, P)`` for a snapshot, consistent with the state written beside them; the
        state itself is not changed, so outputs never alter a trajectory.

        With hydro, P is the EOS of the stored rho and u: a force evaluation takes P from the
        predicted u^{n+1/2} + dt/2 (du/dt)^n (KDK), which differs from the final u^{n+1} by
        O(dt^2) (1.6e-3 relative in an Evrard run). Without hydro, nothing computes densities,
        so H and rho are solved here (the same neighbour number and kernel; a tree built for
        the purpose) and P is 0: renders and analysis see the gas as it is, not the initial H."""
        from sphsim.physics import eos
        if self.hydro:
            if self.ecfg["type"] != "adiabatic" or gas.n == 0:
                return gas.h, gas.rho, gas.P
            e = self.ecfg
            P, _ = eos.compute_eos(gas.rho, gas.u, self.eos_id, e["K"], e["gamma"], e["cs"], e["rho_crit"])
            return gas.h, gas.rho, P
        if gas.n == 0:
            return gas.h, gas.rho, gas.P
        from sphsim.physics import density, kernels, tree as T
        kid = kernels.KERNELS[self.hcfg["kernel"]]
        tree = T.build_tree(gas.pos, gas.mass, self.ndim, leaf_size=int(self.gcfg["leaf_size"]),
                            hsml=np.abs(gas.h))
        capped = []
        h, rho, _, _ = density.compute_density(tree, gas.pos, gas.mass, np.where(gas.h > 0, gas.h, 0.0), self.ndim,
                                               kid, float(self.hcfg["n_neighbours"]), self.box,
                                               tol=float(self.hcfg["h_tolerance"]), capped_out=capped)
        return h, rho, np.zeros(gas.n)

    # ------------------------------------------------------------------------------
    def compute(self, gas: ParticleState, sinks: SinkState, vel=None, u=None, active=None, since=None,
                refit=False) -> None:
        """Fill gas.acc, gas.dudt, gas.pot (+ rho, h, P, cs, omega, vsig, divv) and sinks.acc/pot.

        ``vel`` and ``u`` are the predicted velocities and energies at the force time
        (defaults: the stored ones).  With a boolean ``active`` mask (individual time steps)
        only the active particles' values are replaced; the others keep their last ones, and
        the gravity walk is done for active targets only; ``since`` (time since each
        particle's last force evaluation) lets the inactive particles' h and rho be predicted
        (``_compute_active``).  ``refit``: an active subset may reuse the last evaluation's
        tree topology (``_tree_for``)."""
        if active is not None and not np.all(active):
            self._compute_active(gas, sinks, vel, u, active, since, refit)
            return
        import time as _t
        vel = gas.vel if vel is None else vel
        u = gas.u if u is None else u
        n = gas.n
        acc = np.zeros((n, 3))
        gas.dudt = np.zeros(n)
        pot = np.zeros(n)
        if sinks.n:
            sinks.acc = np.zeros((sinks.n, 3))
            sinks.pot = np.zeros(sinks.n)
        tree = None
        if n == 0:  # every gas particle accreted: only sinks remain
            self.pot_ext = None
            gas.acc, gas.pot = acc, pot
            self.tree = None
            if sinks.n and self.gravity and sinks.n > 1:
                from sphsim.physics import gravity as Gm
                a_ss, p_ss = Gm.gravity_direct(sinks.pos, sinks.mass, self.sink_softening(sinks), self.G)
                sinks.acc += a_ss
                sinks.pot += p_ss
            if sinks.n and self.ext is not None:
                from sphsim.physics import potentials
                a_s, p_s = potentials.external_acceleration(self.ext_id, self.ext_params, sinks.pos, self.G)
                sinks.acc += a_s
                self.pot_ext = np.zeros(0)
                self.pot_ext_sinks = p_s
            return
        need_tree = self.hydro or (self.gravity and self.gcfg["method"] == "tree")
        if need_tree:
            from sphsim.physics import tree as T
            t0 = _t.perf_counter()
            tree = self._tree_for(gas, self._grefit)
            self.stats.add("tree", _t.perf_counter() - t0)
            self.calls["tree"] += 1
        if self.hydro:
            from sphsim.physics import density, hydro
            from sphsim.physics import tree as T
            t0 = _t.perf_counter()
            act = self._gactive
            cand = []
            xtra = []   # (active steps) the one-sided inactive neighbours of the solved rows
            capped = []   # (index, cap) of a particle whose H hit the periodic cap
            h, rho, omega, nn = density.compute_density(
                tree, gas.pos, gas.mass, gas.h, self.ndim, self.kid, float(self.hcfg["n_neighbours"]), self.box,
                adaptive=self.hcfg["smoothing"] == "adaptive", tol=float(self.hcfg["h_tolerance"]),
                lists_out=cand, capped_out=capped,
                **({} if act is None else dict(active=act, rho=gas.rho, omega=gas.omega, extra_out=xtra)))
            # (solved particles, their gather rows r < H_i) for the limiter's neighbour lists
            self.candidates = ((np.arange(gas.n, dtype=np.int64) if act is None else np.flatnonzero(act)),
                               cand[0][0], cand[0][1]) if cand else None
            gas.h, gas.rho, gas.omega = h, rho, omega
            if act is None:
                self.last_nneigh = nn   # (particles within H, itself included; the start's checks)
            if capped and self.capped is None:
                self.capped = (int(gas.ids[capped[0][0]]), float(capped[0][1]))
            T.tree_set_hmax(tree, gas.h)
            zsoft = self._softening_z(gas, sinks, tree) if self.soft_corr else None
            self.stats.add("density", _t.perf_counter() - t0)
            self.calls["density"] += 1
            e = self.ecfg
            from sphsim.physics import eos
            t0 = _t.perf_counter()
            read = None
            if act is not None and cand and xtra and 4 * self.candidates[0].shape[0] < n:
                # a small active subset: P, c_s (and hydro's packed inputs) of the particles
                # its pairs read (the active ones, their gather rows, their one-sided inactive
                # neighbours); the rest are never read and not merged back
                need = np.zeros(n, dtype=np.bool_)
                need[self.candidates[0]] = True
                need[cand[0][1]] = True
                need[xtra[0][1]] = True
                read = np.flatnonzero(need)
                P, cs = gas.P.copy(), gas.cs.copy()
                eos.compute_eos_at(read, gas.rho, u, self.eos_id, e["K"], e["gamma"], e["cs"],
                                   e["rho_crit"], P, cs)
                gas.P, gas.cs = P, cs
            else:
                gas.P, gas.cs = eos.compute_eos(gas.rho, u, self.eos_id, e["K"], e["gamma"], e["cs"], e["rho_crit"])
            v = self.vcfg
            # the density solver's gather rows serve hydro (their one-sided pairs added there;
            # for an active subset from the solver's one-sided inactive neighbours and the
            # transposed gather rows), so hydro needs no tree walk of its own
            if act is None:
                rows = {"gather_rows": cand[0]} if cand else {}
            else:
                rows = dict(active=act, balsara_prev=self._balsara_prev(gas))
                if cand and xtra:
                    eo, en = T.symmetric_active_rows(cand[0], xtra[0], self.candidates[0], gas.pos,
                                                     gas.h, self.box)
                    rows["active_rows"] = (cand[0][0], cand[0][1], eo, en)
                    if read is not None:
                        rows["rows_read"] = read
            a_h, dudt, vsig, divv, curlv = hydro.hydro_forces(
                tree, gas.pos, vel, gas.mass, gas.h, gas.rho, gas.P, gas.cs, gas.omega, gas.alpha,
                self.ndim, self.kid, self.box, visc_form=0 if v["form"] == "signal" else 1, beta=float(v["beta"]),
                balsara=v["switch"] == "balsara", conductivity=float(v["conductivity"]), u=u,
                grav_z=zsoft, **rows)
            acc += a_h
            # du/dt of every EOS: only adiabatic gas integrates it into u; for the others it
            # gives the heat they radiate (``heating``, the energy budget)
            gas.dudt = dudt
            gas.vsig, gas.divv = vsig, divv
            gas.curlv = curlv
            if act is None:
                self.stored_balsara = True
            self.stats.add("hydro", _t.perf_counter() - t0)
            self.calls["hydro"] += 1
        if self.gravity:
            from sphsim.physics import gravity as Gm
            t0 = _t.perf_counter()
            eps = self.softening(gas)
            g = self.gcfg
            if g["method"] == "tree":
                a_g, p_g = Gm.gravity_tree(tree, gas.pos, gas.mass, eps, self.G, float(g["theta"]),
                                           multipole=int(g["multipole"]), active=self._gactive)
            else:
                a_g, p_g = Gm.gravity_direct(gas.pos, gas.mass, eps, self.G, active=self._gactive)
            acc += a_g
            pot += p_g
            if sinks.n:
                self._sink_gravity(gas, sinks, eps, tree, acc, pot, Gm)
            self.stats.add("gravity", _t.perf_counter() - t0)
            self.calls["gravity"] += 1
        self.pot_ext = None
        if self.ext is not None:
            from sphsim.physics import potentials
            t0 = _t.perf_counter()
            a_e, p_e = potentials.external_acceleration(self.ext_id, self.ext_params, gas.pos, self.G)
            acc += a_e
            self.pot_ext = p_e
            if sinks.n:
                a_s, p_s = potentials.external_acceleration(self.ext_id, self.ext_params, sinks.pos, self.G)
                sinks.acc += a_s
                self.pot_ext_sinks = p_s
            self.stats.add("external", _t.perf_counter() - t0)
            self.calls["external"] += 1
        if self.ndim == 2:
            acc[:, 2] = 0.0
        self.tree = tree
        self._stale = None
        gas.acc = acc
        gas.pot = pot

    _gactive = None
    _grefit = False
    candidates = None
    _base = None     # (order array, built cell sizes) of the last tree built from scratch
    REFIT_GROWTH = 2.0
    """A refit tree is kept while no node's cell has grown beyond this factor (see
    ``_tree_for``)."""
    REFIT_FRACTION = 0.5
    """Active subsets of fewer than this fraction of the particles may refit the tree
    (protostar 9500 -> 12000 yr segment, 2 threads: 0.25, 0.6 and 1.0 all saved 0.3-0.4 s
    of ~7 s; a bigger subset's walks pay more for a looser tree than it saves)."""

    def _tree_for(self, gas: ParticleState, refit: bool):
        """The tree of this evaluation.  Built from scratch, or, with ``refit`` for a small
        active subset, the last evaluation's tree refitted to the drifted positions
        (``tree.refit_tree``: same topology and order, new boxes, moments and cell sizes,
        ~60 against ~160 us at N = 3000) while the particles are the same and no node's cell
        has grown beyond ``REFIT_GROWTH`` times its built size.  Neighbour lists do not
        depend on it; the gravity walk's grouping does (within the multipole error).  The
        engine asks for it only after the first substep of a block, so a block's forces do
        not depend on what happened before it (bitwise resume)."""
        from sphsim.physics import tree as T
        hs = gas.h if self.hydro else None
        last, base = self.tree, self._base
        act = self._gactive
        # (not in a periodic box: a particle wrapped across it stretches its leaf over the
        # box, so the refit would be thrown away: Kelvin-Helmholtz, 299 of 310 refits)
        if (refit and act is not None and last is not None and base is not None
                and base[0] is last.order and last.n == gas.n and not np.any(self.box > 0)
                and np.count_nonzero(act) < self.REFIT_FRACTION * gas.n):
            tree, grow = T.refit_tree(last, gas.pos, gas.mass, hsml=hs, half0=base[1])
            self.calls["refit"] = self.calls.get("refit", 0) + 1
            if grow <= self.REFIT_GROWTH:
                return tree
        tree = T.build_tree(gas.pos, gas.mass, self.ndim, leaf_size=int(self.gcfg["leaf_size"]), hsml=hs)
        self._base = (tree.order, tree.half)
        return tree

    def permute_particles(self, order) -> None:
        """The gas was reordered (new particle k = old particle order[k], order = the tree's
        Morton order): relabel the tree and reorder the per-particle arrays kept here."""
        self.candidates = None
        if self.pot_ext is not None and self.pot_ext.shape[0] == order.shape[0]:
            self.pot_ext = np.ascontiguousarray(self.pot_ext[order])
        if self.tree is not None:
            self.tree = self.tree._replace(order=np.arange(order.shape[0], dtype=self.tree.order.dtype))

    def drop_particles(self, keep, n_old: int, gas: ParticleState) -> None:
        """Keep per-particle state in step with ``gas`` after particles were removed between
        force evaluations (sink accretion at a substep): ``keep`` holds the survivors' indices
        among the ``n_old`` particles before.  The density solver's gather rows are carried
        over (the removed particles taken out, the rest renumbered: the rows a re-gather at
        these unchanged positions and h would give), so the limiter needs no tree walk; the
        tree itself is rebuilt only if something asks for it before the next evaluation
        (``current_tree``)."""
        c = self.candidates
        self.candidates = None if c is None else remap_rows(c, keep, n_old)
        for name in ("pot_ext",):
            a = getattr(self, name, None)
            if isinstance(a, np.ndarray) and a.shape[0] == n_old:
                setattr(self, name, np.ascontiguousarray(a[keep]))
        if self.tree is not None:
            self.tree = None
            self._stale = gas

    _stale = None
    tree = None

    def current_tree(self, gas: ParticleState):
        """The tree of the last evaluation, or one built on ``gas`` where there is none for it:
        after ``drop_particles``, and after a restart from a checkpoint (no evaluation yet; the
        limiter's lists at the first block must not depend on whether the run was resumed).
        Neighbour lists do not depend on which of these trees they come from."""
        if self.tree is None and (self._stale is gas or self._stale is None) and gas.n:
            from sphsim.physics import tree as T
            self.tree = T.build_tree(gas.pos, gas.mass, self.ndim, leaf_size=int(self.gcfg["leaf_size"]),
                                     hsml=gas.h if self.hydro else None)
            self._base = (self.tree.order, self.tree.half)
        self._stale = None
        return self.tree

    @property
    def soft_corr(self) -> bool:
        """The adaptive-softening force term is on (``physics.gravity.softening_correction``
        with ``adaptive_softening``, gravity and adaptive-h hydro)."""
        g = self.gcfg
        return bool(self.gravity and self.hydro and g["adaptive_softening"] and g.get("softening_correction", False)
                    and self.hcfg["smoothing"] == "adaptive")

    def _softening_z(self, gas, sinks, tree):
        """Z of the adaptive-softening term (``gravity.softening_grad_h``) for every particle:
        computed for the particles the density solve just solved, from their gather rows at
        the final H; the others (inactive, individual steps) keep their stored Z. Stored in
        ``gas.zsoft``."""
        from sphsim.physics import gravity as Gm
        from sphsim.physics import tree as T
        c = self.candidates
        if c is not None:
            solved, offs, nbr = c
        else:
            act = self._gactive
            solved = np.arange(gas.n, dtype=np.int64) if act is None else np.flatnonzero(act)
            offs, nbr = T.neighbours_gather(tree, gas.pos, np.ascontiguousarray(gas.pos[solved]), gas.h[solved],
                                            self.box)
        eps = self.softening(gas)
        seps = self.sink_softening(sinks) if sinks.n else np.zeros(0)
        z = Gm.softening_grad_h(solved, offs, nbr, gas.pos, gas.mass, gas.h, gas.rho, gas.omega, eps,
                                float(self.gcfg["softening"]), self.ndim, sinks.pos, sinks.mass, seps, self.G)
        zs = gas.zsoft.copy() if gas.zsoft.shape[0] == gas.n else np.zeros(gas.n)
        zs[solved] = z
        gas.zsoft = zs
        return zs

    def _balsara_prev(self, gas):
        """Stored (div v, |curl v|) of every particle from its last force evaluation, for the
        inactive neighbours' Balsara factors (None: recompute them; see hydro_forces)."""
        return (gas.divv, gas.curlv) if self.stored_balsara else None

    stored_balsara = True

    def _compute_active(self, gas, sinks, vel, u, active, since=None, refit=False):
        """Forces for the active subset (density, hydro and the gravity walk run for the active
        particles only, against all particles); results are merged into ``gas``.

        The inactive particles enter as neighbours with their smoothing length and density
        predicted from their last evaluation, a time ``since`` ago, by the continuity
        equation (Springel 2005, sec. 5; GADGET-2's drift):

            rho_j(t) = rho_j exp(-(div v)_j dt),   h_j(t) = h_j exp((div v)_j dt / ndim),

        (the exponent capped at +-1), so their pressure P(rho_j, u_j) and kernel follow the
        flow to first order instead of lagging by a step; their stored values are untouched.
        The active particles' h is predicted the same way: the density solve starts from
        it (the solved h does not depend on the start beyond the tolerance, and a start one
        step closer saves ~5% of the solve's Newton work)."""
        # ``compute`` only rebinds the arrays it fills, so the scratch state shares the rest
        scratch = ParticleState(**{f: getattr(gas, f) for f in ParticleState.ARRAYS})
        if since is not None and self.hydro and gas.n:
            x = np.clip(gas.divv * since, -1.0, 1.0)
            scratch.rho = np.where(active, gas.rho, gas.rho * np.exp(-x))
            scratch.h = gas.h * np.exp(x / self.ndim)
        self._gactive = active
        self._grefit = bool(refit)
        try:
            self.compute(scratch, sinks, vel=vel, u=u)
        finally:
            self._gactive = None
            self._grefit = False
        idx = np.flatnonzero(active)
        for name in ("acc", "dudt", "pot", "h", "rho", "omega", "P", "cs", "vsig", "divv", "curlv", "zsoft"):
            a, b = getattr(gas, name), getattr(scratch, name)
            if b is not a:
                a[idx] = b[idx]

    def sink_softening(self, sinks) -> np.ndarray:
        """Plummer-equivalent softening of the sinks, eps = racc / 2.8: the spline softening
        (Springel 2005) is exactly Newtonian from 2.8 eps = racc on, so all gas outside a
        sink's accretion sphere feels its full -G M / r^2, as in Bate, Bonnell & Price 1995
        (whose accretion test uses the Newtonian potential too). With eps = racc, the choice
        before 2026-12-15, the pull was 33% of Newtonian at racc and 94% at 2 racc, which made
        the inner disk of configs/protostar.yaml sub-Keplerian (v_phi / v_K 0.73-0.86 at
        50-100 au against 0.94-0.98 now) and let it fragment (docs/sinks.md). A pair
        (sink, gas particle) uses the larger of the two softenings, as every pair does.
        ``physics.sinks.gravity_softening: accretion_radius`` keeps the old eps = racc (runs
        checkpointed before the change resume with it, so they continue bit for bit)."""
        from sphsim.physics.gravity import H_FACTOR
        if self.sink_soft_mode == "accretion_radius":
            return sinks.racc.copy()
        return sinks.racc / H_FACTOR

    def _sink_gravity(self, gas, sinks, eps, tree, acc, pot, Gm):
        """Sinks feel the gas (tree walk at sink positions) and everything feels the sinks
        (direct), with the sink softening of ``sink_softening``."""
        g = self.gcfg
        seps = self.sink_softening(sinks)
        if g["method"] == "tree":
            a_s, p_s = Gm.gravity_tree_at(tree, gas.pos, gas.mass, eps, sinks.pos, seps, self.G, float(g["theta"]),
                                          multipole=int(g["multipole"]))
        else:
            a_s, p_s = Gm.gravity_direct_at(gas.pos, gas.mass, eps, sinks.pos, seps, self.G)
        sinks.acc += a_s
        sinks.pot += p_s
        act = self._gactive
        if act is None:
            a_g, p_g = Gm.gravity_direct_at(sinks.pos, sinks.mass, seps, gas.pos, eps, self.G)
            acc += a_g
            pot += p_g
        else:   # an active subset: only its targets (each sum is the all-target one's)
            idx = np.flatnonzero(act)
            a_g, p_g = Gm.gravity_direct_at(sinks.pos, sinks.mass, seps, gas.pos[idx], eps[idx], self.G)
            acc[idx] += a_g
            pot[idx] += p_g
        if sinks.n > 1:
            a_ss, p_ss = Gm.gravity_direct(sinks.pos, sinks.mass, seps, self.G)
            sinks.acc += a_ss
            sinks.pot += p_ss

    def sink_event_gravity(self, gas, targets, removed, sinks_old, sinks_new) -> None:
        """Gravity after a sink event between synchronisation points (individual time steps):
        the active survivors ``targets`` (indices into ``gas``, the surviving gas) are about
        to take their opening half kicks with accelerations computed before the event, and
        the sinks their next kick; without this, gas next to a sink kept the pull of the
        particles just accreted (with their small softening) and of the lighter sink for
        half a step, which in configs/protostar.yaml lost 4% of the total energy (the
        diagnostics' energy budget) where global steps, which evaluate all forces again
        after an event, lose 0.x%.

        For the targets, exactly (direct sums, pair softening max(eps_i, eps_j)):

            a_i += a(new sinks) - a(old sinks) - a(removed gas),   and so phi_i;

        the sinks' own accelerations are summed afresh by direct summation over the surviving
        gas and the other sinks (plus the external field).  ``removed``: ``(pos, mass, eps)``
        of the gas the event took out.  Hydro forces are not corrected (the removed
        particles' pressure on their neighbours inside the accretion sphere's surroundings
        acts half a step longer)."""
        if not self.gravity:
            return
        from sphsim.physics import gravity as Gm
        G = self.G
        t = np.asarray(targets, dtype=np.int64)
        eps = self.softening(gas)
        if t.size:
            tp, te = gas.pos[t], eps[t]
            da = np.zeros((t.size, 3))
            dp = np.zeros(t.size)
            rp, rm, re = removed
            if rm.size:
                a, p = Gm.gravity_direct_at(rp, rm, re, tp, te, G)
                da -= a
                dp -= p
            if sinks_old.n:
                a, p = Gm.gravity_direct_at(sinks_old.pos, sinks_old.mass, self.sink_softening(sinks_old), tp, te, G)
                da -= a
                dp -= p
            if sinks_new.n:
                a, p = Gm.gravity_direct_at(sinks_new.pos, sinks_new.mass, self.sink_softening(sinks_new), tp, te, G)
                da += a
                dp += p
            if self.ndim == 2:
                da[:, 2] = 0.0
            gas.acc[t] += da
            gas.pot[t] += dp
        if sinks_new.n:
            seps = self.sink_softening(sinks_new)
            acc = np.zeros((sinks_new.n, 3))
            pot = np.zeros(sinks_new.n)
            if gas.n:
                acc, pot = Gm.gravity_direct_at(gas.pos, gas.mass, eps, sinks_new.pos, seps, G)
            if sinks_new.n > 1:
                a, p = Gm.gravity_direct(sinks_new.pos, sinks_new.mass, seps, G)
                acc = acc + a
                pot = pot + p
            if self.ext is not None:
                from sphsim.physics import potentials
                a, p = potentials.external_acceleration(self.ext_id, self.ext_params, sinks_new.pos, G)
                acc = acc + a
                self.pot_ext_sinks = p
            if self.ndim == 2:
                acc[:, 2] = 0.0
            sinks_new.acc, sinks_new.pot = acc, pot

    def set_energy(self, rest_pos, rest_mass, rest_eps, pos, vel, mass, eps, w) -> float:
        """Every term of the total energy that involves the particles X (positions ``pos``,
        velocities, masses, softenings ``eps``, specific thermal energies ``w``) given the
        other particles R (``rest_*``):

            E_X = sum_x m_x (v_x^2 / 2 + w_x + phi_ext(x)) + sum_x m_x phi_R(x)
                  + 1/2 sum_{x != y in X} m_x phi_y(x),

        so that E(R + X) = E(R) + E_X; phi by direct summation with the pair softening
        max(eps_i, eps_j) of the force calculation.  The energy a sink event (accretion,
        creation, merging) takes out of the system is E_X before minus E_X after, with X the
        particles it changes (the removed gas and the sinks) and R the untouched gas.  The
        run's own E_pot comes from the tree (relative error ~ 1e-3 at theta = 0.7), so the two
        agree to that accuracy."""
        m = np.asarray(mass, dtype=np.float64)
        if m.shape[0] == 0:
            return 0.0
        v = np.asarray(vel, dtype=np.float64)
        e = 0.5 * float(np.sum(m * np.sum(v * v, axis=1))) + float(np.sum(m * np.asarray(w, dtype=np.float64)))
        if self.gravity:
            from sphsim.physics import gravity as Gm
            if np.shape(rest_mass)[0]:
                _, p = Gm.gravity_direct_at(rest_pos, rest_mass, rest_eps, pos, eps, self.G)
                e += float(np.sum(m * p))
            if m.shape[0] > 1:
                _, p = Gm.gravity_direct(pos, m, eps, self.G)
                e += 0.5 * float(np.sum(m * p))
        if self.ext is not None:
            from sphsim.physics import potentials
            _, p = potentials.external_acceleration(self.ext_id, self.ext_params, pos, self.G)
            e += float(np.sum(m * p))
        return e

    @property
    def radiates(self) -> bool:
        """True when the gas radiates its viscous heat (hydro with a barotropic or isothermal
        EOS: ``heating`` is then needed for the energy budget)."""
        return bool(self.hydro and self.ecfg["type"] != "adiabatic")

    def heating(self, gas: ParticleState, idx) -> np.ndarray:
        """m_i D_i of the particles ``idx``: the heating that a barotropic or isothermal gas
        radiates away (diagnostics ``e_radiated``),

            D_i = du_i/dt + (P_i / rho_i) (div v)_i,

        du/dt being the full SPH energy equation (module hydro) and -(P/rho) div v its
        compressional part, which the barotropic thermal energy w(rho) already follows
        (dw/dt = P / rho^2 drho/dt = -(P / rho) div v, with the grad-h div v of Price 2012
        eq. 100, the same neighbour sum): what remains is the viscous (and conductive)
        heating, 0 in smooth flow.  Only meaningful when ``radiates``."""
        rho = gas.rho[idx]
        with np.errstate(divide="ignore", invalid="ignore"):
            pr = np.where(rho > 0.0, gas.P[idx] / rho, 0.0)
        return gas.mass[idx] * (gas.dudt[idx] + pr * gas.divv[idx])

    def potential_energy(self, gas: ParticleState, sinks: SinkState) -> float:
        """E_pot = 1/2 sum m_i phi_i (self-gravity, pairs counted twice) + sum m_i phi_ext,i."""
        e = 0.0
        if self.gravity:
            e = 0.5 * float(np.sum(gas.mass * gas.pot))
            if sinks.n:
                e += 0.5 * float(np.sum(sinks.mass * sinks.pot))
        if self.pot_ext is not None:
            e += float(np.sum(gas.mass * self.pot_ext))
            if sinks.n:
                e += float(np.sum(sinks.mass * self.pot_ext_sinks))
        return e
