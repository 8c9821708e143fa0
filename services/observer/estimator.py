"""The paper's high-gain observer ("State Estimation via High-Gain Observer"), as a pure estimator.

:class:`HighGainObserver` fuses the VO position, the vanishing-point direction and the looming
speed cue into the tip state; :class:`ObserverGains` holds its gains and the orientation law (see
docs/decisions.md, "The observer's orientation law: descent on the sphere, not the printed one").
Only the standard library and numpy, in Python floats: it runs once per frame on the cart PC (see
``bronchovo bench observer`` for its cost per step).
"""

from __future__ import annotations

import copy
import dataclasses
import math
from typing import Literal

import numpy as np

OrientationLaw = Literal["gradient", "printed", "geodesic"]


@dataclasses.dataclass(frozen=True)
class ObserverGains:
    """Gains and discretisation settings. Defaults: the paper's gains.

    The orientation law, and why it is not the one printed. The paper prints
    ``[phi, theta]' = alpha_o J^T e_d`` with ``e_d = d_hat x d_m`` and calls it gradient descent
    on ``V_o = 1 - d_hat^T d_m``. It is not. The gradient of ``V_o`` in the angles is
    ``-J^T d_m``, so descent is ``eta' = alpha_o J^T d_m``; because ``J^T d_hat = 0`` this equals
    ``alpha_o J^T (d_m - (d_hat^T d_m) d_hat)``, the projection of ``d_m`` onto the tangent plane
    at ``d_hat``, whose norm is sin(misalignment) as the paper says of ``e_d``. ``d_hat x d_m``
    has the same norm but is that tangent vector turned by 90 degrees about ``d_hat``: for a small
    error ``d_m = d_hat + delta`` (``delta`` tangent) it gives ``J^T (d_hat x delta)``, a step
    perpendicular to the error, so the printed law makes the estimate circle the measurement
    instead of converging. ``orientation_law="printed"`` keeps the printed one for that
    comparison only.

    Two readings of "gradient descent on ``V_o``" follow. ``"gradient"`` descends in the angles,
    ``eta' = alpha_o J^T d_m``, which moves ``d_hat`` at ``alpha_o J J^T``: the phi column of
    ``J`` has norm sin(theta), so the azimuth corrects at ``alpha_o sin^2 theta`` and not at all
    at ``theta = 0``. That pole is the world x axis, the trachea's direction, where every run
    starts. ``"geodesic"`` descends on the sphere itself (the Riemannian gradient of ``V_o``:
    ``d_hat`` turns toward ``d_m`` along the great circle, at ``alpha_o * angle``), the same
    direction and, for small errors, the same rate as the angle gradient away from the pole, with
    no pole at all. It is the default, so the ``paper`` preset is the paper's gains with the
    descent its text describes; ``"gradient"`` stays selectable for comparison.

    The discretisation settings (``error_lpf_tau_s`` and below) are not in the paper, which says
    only "forward-Euler updates, clamp angle and speed increments, and low-pass filter the error
    terms"; they were chosen by ``bronchovo bench observer`` (see :class:`HighGainObserver`).
    """

    alpha_o: float = 15.0  # orientation gain, 1/s
    alpha_p: float = 8.0  # position (cross-track) gain, 1/s
    k_par: float = 0.35  # along-track blend
    alpha_v: float = 6.0  # speed gain on the along-track error, 1/s^2
    k_v: float = 1.2  # speed-cue weight, 1/s
    l_kappa: float = 0.2  # scale adaptation gain
    kappa_min: float = 0.01
    kappa_max: float = 100.0
    kappa_init: float = 1.0
    # Not given by the paper; chosen in the observer study (bronchovo bench observer).
    error_lpf_tau_s: float = 0.05  # low-pass on e_p, the orientation error and r_v; 0 disables
    max_angle_step_rad: float = 0.2  # clamp on |delta phi|, |delta theta| per substep
    max_speed_step_mm_s: float = 5.0  # clamp on |delta v_hat| per substep
    max_gap_substeps: int = 40  # a gap longer than this many dt is integrated as only this long
    # The descent on the sphere (class doc): the angle gradient has a pole where every run starts.
    orientation_law: OrientationLaw = "geodesic"

    def __post_init__(self) -> None:
        if self.orientation_law not in ("gradient", "printed", "geodesic"):
            raise ValueError(f"orientation_law {self.orientation_law!r}: gradient, printed or geodesic")
        if not 0 < self.kappa_min <= self.kappa_init <= self.kappa_max:
            raise ValueError("need 0 < kappa_min <= kappa_init <= kappa_max")

    @classmethod
    def preset(cls, name: str) -> ObserverGains:
        """``paper`` (the defaults), ``tuned`` (the study's best causal variant) or ``drift`` (live VO)."""
        try:
            return PRESETS[name]
        except KeyError:
            raise ValueError(f"observer preset {name!r}: one of {', '.join(PRESETS)}") from None


@dataclasses.dataclass(frozen=True, slots=True)
class ObserverInnovations:
    """The (filtered) error terms of one step; zeros where the measurement was absent."""

    e_p: tuple[float, float, float]
    e_par: float
    e_perp: tuple[float, float, float]
    e_d: tuple[float, float, float]  # d_hat x d_m, as the paper defines it (for reporting)
    r_v: float


@dataclasses.dataclass(frozen=True, slots=True)
class ObserverState:
    """The estimate after one step. Arrays are built on access, the step itself stays in floats."""

    t: float
    p: tuple[float, float, float]
    phi: float
    theta: float
    speed: float
    kappa: float
    innovations: ObserverInnovations
    measured: tuple[bool, bool, bool]  # which of p_m, d_m, v_tilde this step had

    @property
    def position(self) -> np.ndarray:
        return np.array(self.p)

    @property
    def direction(self) -> np.ndarray:
        return np.array(_axis(self.phi, self.theta))


def _axis(phi: float, theta: float) -> tuple[float, float, float]:
    st = math.sin(theta)
    return math.cos(theta), st * math.cos(phi), st * math.sin(phi)


def _angles(d: tuple[float, float, float]) -> tuple[float, float]:
    """(phi, theta) of a unit axis: the paper's theta = arccos d_x, phi = atan2(d_z, d_y)."""
    return math.atan2(d[2], d[1]), math.acos(max(-1.0, min(1.0, d[0])))


def _clamp(x: float, limit: float) -> float:
    return limit if x > limit else -limit if x < -limit else x


def _unit3(v) -> tuple[float, float, float]:
    x, y, z = float(v[0]), float(v[1]), float(v[2])
    n = math.sqrt(x * x + y * y + z * z)
    if not n > 1e-12 or not math.isfinite(n):
        raise ValueError("d_m must be a finite non-zero 3-vector")
    return x / n, y / n, z / n


class HighGainObserver:
    """``update(t, p_m=None, d_m=None, v_tilde=None) -> ObserverState``; one call per frame.

    It fuses a drifting VO position ``p_m`` (mm, world frame), a vanishing-point forward
    direction ``d_m`` (unit, world frame) and a scaled looming speed cue ``v_tilde ~ kappa v``
    into the tip state: position ``p_hat``, forward angles ``(phi, theta)`` of
    ``d_hat = [cos th, sin th cos ph, sin th sin ph]``, insertion speed ``v_hat`` (mm/s) and the
    cue's unknown scale ``kappa_hat``. Any measurement may be absent on a step; its innovation is
    then skipped.

    Discretisation (the paper: "forward-Euler updates, clamp angle and speed increments, and
    low-pass filter the error terms"): each step integrates the laws over the time since the
    previous step (at most ``max_gap_substeps`` dt of it; a repeated stamp integrates nothing) in
    Euler substeps of at most the nominal ``dt``; ``e_p``, the orientation error and ``r_v`` pass
    through a first-order low-pass of time constant ``error_lpf_tau_s``; the angle and speed
    increments of a substep are clamped. The paper gives none of these numbers; they are in
    :class:`ObserverGains`, chosen by ``bronchovo bench observer``.

    The first call with a ``d_m`` initialises the angles from it (the paper's
    ``theta = arccos d_x``, ``phi = atan2(d_z, d_y)``); until then the
    orientation is ``initial_direction``. The position starts at
    ``initial_position`` (the world origin, the entry point, by default).
    """

    def __init__(
        self,
        gains: ObserverGains | None = None,
        dt: float = 0.05,
        initial_position=(0.0, 0.0, 0.0),
        initial_direction=(1.0, 0.0, 0.0),
    ) -> None:
        if not dt > 0:
            raise ValueError("dt must be positive")
        self.gains = gains or ObserverGains()
        self.dt = float(dt)
        self.p = [float(x) for x in initial_position]
        d0 = _unit3(initial_direction)
        self.phi, self.theta = _angles(d0)
        self.v = 0.0
        self.kappa = self.gains.kappa_init
        self.t: float | None = None
        self.initialised = False  # orientation taken from a measurement yet
        self._ep = [0.0, 0.0, 0.0]  # low-passed innovations
        self._ed = [0.0, 0.0, 0.0]  # low-passed orientation error (law-dependent, world frame)
        self._rv = 0.0
        self._fresh = [True, True, True]  # a filter restarts at its first sample

    # Everything update() reads that __init__ does not set from its arguments: with these restored,
    # the next update is the one the original would have made (the observer's checkpoint).
    _STATE_FIELDS = ("p", "phi", "theta", "v", "kappa", "t", "initialised", "_ep", "_ed", "_rv", "_fresh")

    def state_dict(self) -> dict:
        """The estimate and the filters' memory, in plain floats and lists (msgpack or JSON)."""
        return {name: copy.copy(getattr(self, name)) for name in self._STATE_FIELDS}

    def load_state_dict(self, state: dict) -> None:
        """Continue from :meth:`state_dict`'s output; a missing or malformed field raises ValueError."""
        try:
            p, ep, ed, fresh = ([float(x) for x in state[k]] for k in ("p", "_ep", "_ed", "_fresh"))
            scalars = {k: float(state[k]) for k in ("phi", "theta", "v", "kappa", "_rv")}
            t = None if state["t"] is None else float(state["t"])
            initialised = bool(state["initialised"])
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"observer state: {exc!r}") from None
        values = [*p, *ep, *ed, *scalars.values(), *(() if t is None else (t,))]
        if (
            len(p) != 3
            or len(ep) != 3
            or len(ed) != 3
            or len(fresh) != 3
            or not all(map(math.isfinite, values))
        ):
            raise ValueError("observer state: p, _ep, _ed, _fresh must be finite 3-vectors")
        self.p, self._ep, self._ed, self._fresh = p, ep, ed, [bool(f) for f in fresh]
        self.phi, self.theta, self.v, self.kappa, self._rv = scalars.values()
        self.t, self.initialised = t, initialised

    def update(self, t: float, p_m=None, d_m=None, v_tilde: float | None = None) -> ObserverState:
        t = float(t)
        d_m = _unit3(d_m) if d_m is not None else None
        if p_m is not None:
            p_m = (float(p_m[0]), float(p_m[1]), float(p_m[2]))
            if not all(map(math.isfinite, p_m)):
                raise ValueError("p_m must be finite")
        if v_tilde is not None:
            v_tilde = float(v_tilde)
            if not math.isfinite(v_tilde):
                raise ValueError("v_tilde must be finite")
        if d_m is not None and not self.initialised:
            self.phi, self.theta = _angles(d_m)
            self.initialised = True

        if self.t is None:
            elapsed = self.dt
        else:  # a repeated or older stamp moves nothing; a long gap coasts at most max_gap_substeps dt
            elapsed = min(max(t - self.t, 0.0), self.gains.max_gap_substeps * self.dt)
        self.t = t
        n_sub = max(1, math.ceil(elapsed / self.dt - 1e-9))
        h = elapsed / n_sub  # never more than dt: explicit Euler with these gains needs it
        for _ in range(n_sub):
            innovations = self._substep(h, p_m, d_m, v_tilde)
        return ObserverState(
            t,
            (self.p[0], self.p[1], self.p[2]),
            self.phi,
            self.theta,
            self.v,
            self.kappa,
            innovations,
            (p_m is not None, d_m is not None, v_tilde is not None),
        )

    def _lowpass(self, h: float) -> float:
        tau = self.gains.error_lpf_tau_s
        return 1.0 if tau <= 0 else h / (tau + h)

    def _substep(self, h: float, p_m, d_m, v_tilde) -> ObserverInnovations:
        g = self.gains
        a = self._lowpass(h)
        phi, theta, v, kappa = self.phi, self.theta, self.v, self.kappa
        sp, cp, st, ct = math.sin(phi), math.cos(phi), math.sin(theta), math.cos(theta)
        dx, dy, dz = ct, st * cp, st * sp
        p = self.p

        # Position innovations: e_p = p_m - p_hat, split along and across d_hat.
        if p_m is not None:
            ep = self._ep
            for i in range(3):
                e = p_m[i] - p[i]
                ep[i] = e if self._fresh[0] else ep[i] + a * (e - ep[i])
            self._fresh[0] = False
            e_par = dx * ep[0] + dy * ep[1] + dz * ep[2]
            e_perp = (ep[0] - e_par * dx, ep[1] - e_par * dy, ep[2] - e_par * dz)
            e_p = (ep[0], ep[1], ep[2])
        else:  # a dropout: the channel's filter restarts at its next sample instead of blending a stale one
            e_p, e_par, e_perp = (0.0, 0.0, 0.0), 0.0, (0.0, 0.0, 0.0)
            self._fresh[0] = True

        # Speed residual r_v = v_tilde - kappa_hat v_hat.
        if v_tilde is not None:
            r = v_tilde - kappa * v
            self._rv = r if self._fresh[2] else self._rv + a * (r - self._rv)
            self._fresh[2] = False
            r_v = self._rv
        else:
            r_v = 0.0
            self._fresh[2] = True

        # Orientation: e_d = d_hat x d_m (the paper's, reported) and the law's own error vector.
        if d_m is not None:
            mx, my, mz = d_m
            e_d = (dy * mz - dz * my, dz * mx - dx * mz, dx * my - dy * mx)
            if g.orientation_law == "printed":
                err = e_d
            else:  # tangent projection of d_m at d_hat: the gradient of V_o, up to J^T
                c = dx * mx + dy * my + dz * mz
                err = (mx - c * dx, my - c * dy, mz - c * dz)
            ed = self._ed
            for i in range(3):
                ed[i] = err[i] if self._fresh[1] else ed[i] + a * (err[i] - ed[i])
            self._fresh[1] = False
        else:
            e_d = (0.0, 0.0, 0.0)
            self._fresh[1] = True

        # Euler step of every law from the same (pre-step) estimates.
        k_par_e = g.k_par * e_par
        p[0] += h * (v * dx + g.alpha_p * (e_perp[0] + k_par_e * dx))
        p[1] += h * (v * dy + g.alpha_p * (e_perp[1] + k_par_e * dy))
        p[2] += h * (v * dz + g.alpha_p * (e_perp[2] + k_par_e * dz))

        if d_m is not None:
            self._turn(h, dx, dy, dz, sp, cp, st, ct)

        dv = h * (g.alpha_v * e_par + g.k_v * r_v)
        self.v = v + _clamp(dv, g.max_speed_step_mm_s)
        if v_tilde is not None:
            kappa = kappa + h * g.l_kappa * r_v * v
            self.kappa = g.kappa_max if kappa > g.kappa_max else g.kappa_min if kappa < g.kappa_min else kappa
        return ObserverInnovations(e_p, e_par, e_perp, e_d, r_v)

    def _turn(self, h: float, dx, dy, dz, sp, cp, st, ct) -> None:
        g = self.gains
        ex, ey, ez = self._ed
        limit = g.max_angle_step_rad
        if g.orientation_law == "geodesic":
            # Rotate d_hat towards the tangent error by alpha_o * h * angle (|e| = sin angle). The
            # low-passed error was built at earlier d_hat's, so only its part in the tangent plane at
            # this one counts: along d_hat it would make cos d + sin u a non-unit vector.
            c = ex * dx + ey * dy + ez * dz
            ex, ey, ez = ex - c * dx, ey - c * dy, ez - c * dz
            s = math.sqrt(ex * ex + ey * ey + ez * ez)
            if s < 1e-12:
                return
            step = min(g.alpha_o * h * math.asin(min(1.0, s)), limit)
            ux, uy, uz = ex / s, ey / s, ez / s
            cs, sn = math.cos(step), math.sin(step)
            nx, ny, nz = cs * dx + sn * ux, cs * dy + sn * uy, cs * dz + sn * uz
            phi = math.atan2(nz, ny) if ny * ny + nz * nz > 1e-18 else self.phi
            self.phi, self.theta = phi, math.acos(max(-1.0, min(1.0, nx)))
            return
        # eta' = alpha_o J^T err, with J's columns d d/d phi and d d/d theta.
        j_phi = -st * sp * ey + st * cp * ez
        j_theta = -st * ex + ct * cp * ey + ct * sp * ez
        phi = self.phi + _clamp(h * g.alpha_o * j_phi, limit)
        theta = self.theta + _clamp(h * g.alpha_o * j_theta, limit)
        if theta < 0.0:  # d(phi, -theta) = d(phi + pi, theta): keep theta in [0, pi]
            theta, phi = -theta, phi + math.pi
        if theta > math.pi:  # past the far pole: the same axis with theta reflected, phi turned
            theta, phi = 2 * math.pi - theta, phi + math.pi
        self.phi, self.theta = math.remainder(phi, 2 * math.pi), theta


# "tuned": the best of the observer study's grid (evaluation/observer_study.py,
# `bronchovo bench observer --tune` re-runs the search), chosen on trajectories
# disjoint from the reported ones. It trusts the position trace far less than
# the paper (alpha_p 0.25 against 8) and leans on the heading and speed
# channels; with white position noise that is the right trade, but against a
# VO trace whose error is slow drift it gives up less than it seems, since the
# observer's own dead reckoning also drifts. Both stay selectable.
#
# "drift": for the live pipeline, where the VO's error is not white noise but
# scale drift, and the looming cue is the metric, depth-aware speed (so kappa
# is 1 and is not adapted, l_kappa = 0). Along-track motion comes from that
# speed alone (alpha_v = 0, k_par small), direction from the heading, and the VO
# only trims slowly (alpha_p 0.02). Chosen from a grid on the fly-throughs of
# evaluation seeds 100 and 101, which `bronchovo bench accuracy` does not use.
PRESETS: dict[str, ObserverGains] = {
    "paper": ObserverGains(),
    "tuned": ObserverGains(alpha_p=0.25, k_par=2.0, alpha_v=1.0),
    "drift": ObserverGains(alpha_o=5.0, alpha_p=0.02, k_par=0.05, alpha_v=0.0, l_kappa=0.0),
}
