"""The map-aided estimator: where the tip is in the pre-operative airway map, as a particle filter.

A pure core (numpy and scipy only) in the pattern of :mod:`services.observer.estimator`:
:class:`MapLocaliser` (``update(...) -> MapEstimate`` once per frame) and its tunables,
:class:`MapLocaliserConfig` (see docs/decisions.md, "Map localiser: each particle its own cue scale,
moved along its camera axis").
"""

from __future__ import annotations

import dataclasses
import logging
import math
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from shared.airway_map import AirwayMap
from shared.geometry import orthonormal_frame, rotation_angle

log = logging.getLogger(__name__)

Status = str  # "ok", "ambiguous" or "lost"


HEADING_MODELS = ("matched", "mix")  # MapLocaliserConfig.heading_model
MOTION_DIRECTIONS = ("camera", "vo")  # MapLocaliserConfig.motion_direction


@dataclasses.dataclass(frozen=True)
class MapLocaliserConfig:
    """Every tunable of the map-aided estimator. Defaults chosen with ``bench navigation``."""

    # 1500: on bench navigation 600 gave 27.9 mm mean ATE over 24 runs, 1500 23.0 (fewer lost carinas);
    # it still runs well above 15 Hz on one core.
    n_particles: int = 1500
    # Start (the default registration: in the trachea, looking down it).
    start_s_mm: float = 5.0  # the clinician starts just inside the trachea; the registration origin
    start_s_sigma_mm: float = 3.0  # how well "just inside" is known
    start_offset_frac: float = 0.25  # of the radius: a start near the axis, not at the wall
    start_tilt_rad: float = 0.05  # how far "looking down it" may be off the trachea's axis
    start_view: str = "head"  # the view the clinician starts in (START_VIEWS): the roll about the trachea
    start_roll_sigma_rad: float = 0.35  # how well that view is held (20 degrees)
    # Motion noise.
    speed_sigma_frac: float = 0.15  # looming speed error, a fraction of the speed
    speed_sigma_mm_s: float = 0.4  # and an absolute floor (pauses still wobble)
    # The looming cue's scale is the depth network's: on the sim it reads 0.6x to 1.7x the true speed,
    # by sequence and by depth into the lung.
    # Each particle carries its own scale kappa (v_true = v_cue / kappa); the map's distances between
    # carinas observe it, as the paper's kappa is observed by its position channel.
    kappa_sigma_log: float = 0.35  # initial spread of log kappa (a cue off by up to ~2x either way)
    kappa_walk_log: float = 0.05  # per sqrt(s): the cue's scale drifts (seen 0.9x to 1.7x within one minute)
    speed_walk_mm_s2: float = 1.5  # how fast a particle's own speed wanders with no looming cue
    blind_speed_mm_s: float = 3.0  # the spread of speeds a blind particle may take (operator: 2-6)
    # With no VO rotation (a blackout, a lost VO) each particle's camera turns by this share of its
    # centreline's turn: the tip is steered along the airway, lagging its bends. Held (0), a cloud
    # that went on into a child unseen looks tens of degrees off the view there and is taken by the
    # other child or the carina ahead (seen: 337, into LUL.1 turning 32 deg, never back in two of
    # three filter seeds). The simulated camera takes 0.5-0.75 of the centreline's turn over 3 s
    # (median 11 deg off; held 24, all of it 17; scratch follow_frac.py). 3 s blackouts at 1/4, 1/2
    # and 3/4 of each of the 25 simulated procedures (bench, held-out 320-327 and 330-337), more
    # than 3 s to be back: 8 of 75 held, 3 with 0.5, 5 with 0.75, 6 with all of the turn (scratch
    # relocpos.py; with the shallower opening curve tried beside it, 7, 2, 1 and 3). Redrawing the
    # blind particles' speeds around standing still as well was not kept (9 of 75, all of the turn).
    blind_turn_share: float = 0.5
    # A step without a looming cue (missing for 30 to 40 % of the frames of some procedures, in runs
    # of seconds where the flow fit fails, often as the scope goes on through a carina) relaxes each
    # particle's speed toward the cue's recent mean (this time constant, s), at its own kappa. Before,
    # each kept its last speed (seen: procedure 322, the cloud stopped 2 mm short of a carina while
    # the scope went on at 4.5 mm/s, lost after it), or took the VO's step scaled by the mm per VO
    # unit learnt from the cue (seen: -12 mm/s against a true 5 on 324's retraction). Bench
    # navigation, 3 filter seeds: mean ATE 2.8 -> 2.8 mm on the bench procedures and 3.1 -> 2.6 on
    # 320-327 (1 s: 2.8 and 3.0 with the VO's step kept; 2 s with it: 2.8 and 2.9).
    speed_memory_s: float = 2.0
    offset_walk_mm: float = 0.6  # per sqrt(s): lateral drift the VO does not see
    # Share of the particles a second that jump along the airway. 0.2 was chosen when the heading model
    # lost carinas; with the matched heading, 0.1 scored 3.3 mm mean ATE on the bench procedures and
    # 3.2 on 320-327 (0.2: 3.5 and 3.2), top-1 93 and 92 % (92 and 92), every 3 s blackout back
    # within 0.7 s (3 filter seeds).
    jump_per_s: float = 0.1
    jump_sigma_mm: float = 8.0  # by this much (normal)
    # The VO's rotation error, measured on bench navigation's recordings against the truth: per frame
    # (10 fps) a median of 0.3 degrees when it barely turns, growing with the turn (0.5 at 1-2 degrees,
    # 1.0 at 4-8, p90 4); so each step's noise is a walk plus a share of the VO's own turn.
    rot_walk_rad: float = 0.016  # per sqrt(s): the VO's rotation noise per particle
    rot_turn_frac: float = 0.3  # and this share of the VO's turn on the step
    # The VO's rotation error per frame falls with its RANSAC inliers (median 1.3 degrees below 30,
    # 0.25 at 200) and comes in runs just before it loses track (seen on procedure 304: 15 degrees
    # of false turn in 0.8 s at 15 to 60 inliers, at the first carina). A step on fewer inliers than
    # this turns as many particles toward the heading as the step after a gap (bench navigation, 3
    # filter seeds: 304, lost in two of them before, held in all three; mean ATE 6.8 -> 4.0 mm on the
    # bench procedures and 4.3 -> 3.8 on 320-327; 50 scored the same).
    vo_weak_inliers: int = 30
    rot_walk_blind_rad: float = 0.06  # per sqrt(s) while the VO is not tracking
    # A VO that turns more than this on one step is not believed (seen: re-initialisations that jump
    # by 25 degrees); nor is its step across frames it did not track (seen: off by as much as the true
    # turn, or more). The particles' cameras then hold their orientation, with the blind walk.
    vo_max_turn_rad_s: float = 1.4  # 80 degrees a second (8 a frame at 10 fps; the sim's tip turns <= 45)
    heading_reset_per_s: float = 0.3  # share of the particles a second turned toward the heading
    heading_reset_max_rad: float = 0.2  # by at most this much
    heading_reset_after_gap: float = 0.3  # share turned on the step after the VO's gap or jump
    heading_reset_after_gap_max_rad: float = 0.45  # by at most this much
    # Measurement model.
    ray_sigma_rad: float = 0.12  # a lumen ray's spread around the predicted opening (~7 deg)
    heading_sigma_rad: float = 0.15  # the heading against the predicted one
    # The measured heading is the weighted mean of the measured rays (services/depth/heading.py), so
    # "matched" predicts it as the same weighted mean of the openings those rays are read as; "mix"
    # predicts the mean of every opening the particle has, which is wrong whenever the detector
    # misses one: a camera turned by half the angle between two openings then fits a single lumen
    # best (seen on 304: the cloud 25 to 35 degrees off at the first carina, in the wrong main
    # bronchus after it). Bench navigation, 3 filter seeds: mean ATE 4.0 -> 3.6 mm on the nine
    # bench procedures and 3.8 -> 3.4 mm on the held-out 320-327.
    heading_model: str = "matched"
    ray_power: float = 1.0  # weight of the per-lumen ray term
    heading_power: float = 1.0  # weight of the heading term
    # The tip moves along its own axis (the paper's kinematics, p' = v d; seen on the sim: the true
    # step is within a few degrees of the camera axis), so "camera" moves each particle along its
    # camera axis; "vo" uses the VO's translation direction (median 0.95 cosine to the truth: noisier).
    motion_direction: str = "camera"
    likelihood_power: float = 0.5  # tempering of each frame's likelihood (frames' errors are correlated)
    ray_outlier: float = 0.05  # floor of a ray's likelihood: a false or misplaced detection
    # Each lumen's median depth (the heading's ray weight) against the distance to the opening it is
    # read as: an absolute cue of how far the next carina is, which the looming speed (off by 0.5x
    # to 1.3x by sequence on the sim) and the rays' directions cannot give. At 1.0 it had been
    # balancing the branch report's early naming of the child (see MapLocaliser._before_bend);
    # with that gone, half the weight fits better. Bench navigation's 9 procedures, 3 filter seeds,
    # top-1 / ATE with the report by the branch's tube (a rule in between, since replaced): 0.4:
    # 96.6 % / 2.29 mm; 0.5: 97.1 % / 2.15; 0.65: 96.8 % / 2.19; 0.8: 96.9 % / 2.18; 1.0: 96.8 % /
    # 2.18 (2 seeds); without it (0) the estimate lags: 94.8 % / 3.64 mm. With the bend rule, 1.0
    # against 0.5: 96.3 and 96.6 % (held-out 320-327: 96.2 and 96.3 %).
    lumen_depth_power: float = 0.5
    # (MAD 0.15 on the fit.) Chosen on bench navigation's 9 procedures and seeds 320-323: 0.25 either
    # way lost more carinas; 0.5 either way lost one of 320-323 by reading a deep view as far away.
    # A box reading deeper than its model once cost less (sigma 0.7) than one reading shallower, for
    # boxes that look through the opening into the airway beyond. With the heading's orientation
    # bias gone ("matched"), that asymmetry was what made the estimate run ahead of the truth along
    # the airway (+2.1 mm on the right branch on the bench procedures, +0.9 held-out; symmetric:
    # +1.5 and +0.5), and mean ATE fell 3.6 -> 3.5 and 3.4 -> 3.2 mm without it.
    lumen_depth_sigma_log: float = 0.35
    # The lumens' depths and the looming speed are read off the same depth network in the same
    # frames, so they share its scale error: over the 17 bench procedures, each one's median log
    # ratio of lumen depth to its model (at the truth) against that of the speed cue to the true
    # speed correlates at r 0.71, with slope 0.46. So a particle's kappa (the cue's speed over the
    # true) scales the depths it expects too: seen ~ kappa**lumen_depth_kappa * model. With none
    # (0), a procedure whose network reads shallow ran ahead along the airway by up to 4 mm.
    # Bench navigation, 3 filter seeds: 0 scored 3.3 mm mean ATE (81 % within 5 mm) on the bench
    # procedures and 3.2 (87 %) on 320-327; 0.5, 2.8 (90 %) and 3.1 (90 %); 1, 2.7 (91 %) and
    # 3.3 (89 %): a kappa made to explain the depths too moves the estimate too fast (seen on 324,
    # lost on a fast retraction out of a leaf). With speed_memory_s: 0.5, 2.8 (89 %) and 2.6 (92 %);
    # 0.3, 3.1 (85 %) and 2.9 (90 %). The unknown start view's main bronchus is a coin toss either
    # way (0.5: 3.3 and 8.2 mm, 324 lost in all 3 filter seeds; 0.3: 7.7 and 4.6 mm).
    # Per procedure the depths' log error scatters about 0.08 around half the speed's, and where it
    # reads shallower the estimate leads (318, 313, ext 305: +2 mm along the airway). A depth scale
    # of each particle's own on top (a prior of 0.1 in log) took those leads down (2.8 -> 2.3,
    # 3.1 -> 2.5, 2.7 -> 2.4 mm) but lost 309 at a carina in all 3 filter seeds: 2.5 -> 2.8 mm mean
    # ATE on the bench procedures, 2.7 -> 2.6 held-out. Not kept.
    lumen_depth_kappa: float = 0.5
    lumen_depth_floor_mm: float = 14.0  # the median depth of a box right at its opening
    lumen_depth_outlier: float = 0.1
    # How far into a child its opening's centre is seen, by the particle's distance to its branch end:
    # (parent radii before the end, child radii into the child) knots, linear between them and held at
    # the ends. Deeper when nearer: close to the carina the box holds the child's lumen beyond its
    # mouth. Fitted on bench navigation's procedures (300-318, the truth's pose against the recorded
    # rays, the median depth that points each ray at its child; scratch ray_model.py); the held-out
    # 320-327 gave the same medians within 0.25 radii. The law before, 1.3 radii within 3.5 parent
    # radii of the end and 0.3 from 6.5 on, was up to 2.5 radii short near the carina (rays 6-20 deg
    # off there), which a ray spread widened near carinas had stood in for: the estimate crossed
    # early. Bench navigation, 3 filter seeds, map row: top-1 95.7 -> 96.4 % and 95.6 -> 96.2 %
    # held-out; ATE 2.26 -> 2.18 and 1.97 -> 1.91 mm; held-out within 5 mm 98.6 -> 97.1 %.
    # Every knot 0.25 shallower scored better in the map row (ATE 2.16 -> 2.04, held-out 2.02 ->
    # 1.83 mm; top-1 96.6 -> 96.3 and 96.3 -> 96.6 %) but with the start view unknown took the wrong
    # bronchus in runs of 309 and 324 (6.6 and 15.0 mm): not kept.
    child_depth_curve: tuple[tuple[float, float], ...] = (
        (0.5, 3.75),
        (1.25, 2.5),
        (1.75, 2.25),
        (2.5, 2.0),
        (3.5, 1.75),
        (5.0, 1.25),
        (7.0, 0.75),
    )
    # Each lumen box's angular half-extent (Heading.half_angles_rad) against atan(r / D), with r the
    # map's radius of the opening the ray is read as and D the distance to where the particle sees
    # it (child_depth_curve): the distance to the carina without the depth network's scale, which
    # reads narrow airways deeper than wide ones. The box holds more than the opening's mouth, by a
    # factor that depends on how near the carina is (knots as in child_depth_curve: parent radii
    # before the end, measured over predicted), fitted at the truth's pose on bench navigation's
    # procedures 300-318 (scratch size_calib.py; within about 0.06 in log, MAD, against 0.15 for the
    # boxes' median depths). Off by default: on bench navigation's procedures it named the child
    # late, top-1 96.5 -> 95.1 % (power 1, 3 procedures, 2 filter seeds) and 96.2 -> 95.1 % (power
    # 0.5, sigma 0.3, 5 procedures). Near the carina its likelihood along the airway peaks 1.5 mm
    # behind the truth (the rays' and heading's 0.5 mm behind), so the size must first be modelled
    # where the tip has just entered a child and still sees its parent's carina.
    box_size_power: float = 0.0
    box_size_sigma_log: float = 0.15
    box_size_outlier: float = 0.1  # a box cut by the image's edge, or two lumens in one box
    box_size_curve: tuple[tuple[float, float], ...] = (
        (0.75, 1.35),
        (1.25, 1.25),
        (1.75, 1.38),
        (2.5, 1.39),
        (3.5, 1.34),
        (5.0, 1.13),
        (7.0, 1.15),
        (10.0, 1.17),
    )
    child_depth_radii: float = 1.3  # the openings the "mix" heading model weights by their distance
    far_depth_radii: float = 0.0  # the far lumen sits this many radii past the branch end
    # Children are told apart within this many parent radii of the branch end (seen: 2 lumens from ~12).
    visible_radii: float = 12.0
    visible_width_radii: float = 1.0  # softness of that distance (logistic width)
    count_match: float = 0.7  # P(detected lumens = predicted)
    count_off_by_one: float = 0.25
    count_off_more: float = 0.05
    # Log-likelihood bonus per frame for the child a track was tied to. 3.0 (before tempering) hurt:
    # ATE 23.0 mm against 18.1 without and 19.3 at 0.3 (24 runs), so it only nudges.
    track_vote: float = 0.3
    wall_margin_mm: float = 0.5  # the tip stays this far inside the wall
    # Branch transitions.
    child_choice_kappa: float = 4.0  # how strongly a crossing particle follows the heading
    child_choice_floor: float = 0.15  # every child gets at least this share (the heading may lie)
    # Resampling and relocalisation.
    resample_below: float = 0.5  # of N: resample when n_eff falls below
    min_group_mass: float = 1e-4  # a branch holding less probability than this may lose its particles
    min_group_share: float = 0.05  # a branch holding more keeps at least this share of the particles
    group_by_roll: bool = True  # groups are branch x roll half (else branch alone)
    blind_after_s: float = 1.0  # this long without any measurement is a blackout
    # Share of particles re-drawn when measurements come back. A 3 s blackout mostly leaves the cloud
    # where it was, and the re-drawn, spread over the neighbourhood at the mean weight and turned to
    # look down their branches, are what a momentary fit pulls the estimate to (seen: procedure 300,
    # 3 mm off at the blackout's end and 39 mm off after it, with 0.3; 320, lost for good with 0.15,
    # into a branch 80 degrees off the camera's axis). With none, every 3 s blackout of the 17 bench
    # procedures (3 filter seeds) is back within 1.9 s (with 0.15: one never, one after 8.8 s), and
    # 8 s blackouts are no worse (one filter seed: 10 of 17 back, 9 within 3 s, as with 0.15); both
    # measured at jump_per_s 0.2. At the current 0.1: every 3 s blackout back within 0.7 s, 11 of 17
    # back after 8 s (9 within 3 s). A collapse of the fit still re-draws (reinject_max).
    reinject_after_blind: float = 0.0
    reinject_max: float = 0.15  # most particles re-drawn on one step when the fit collapses
    reinject_roll_share: float = 0.5  # of the re-drawn, the share given a random roll about their branch
    # The fit has collapsed when the short-term mean likelihood falls below this times the long-term.
    collapse_ratio: float = 0.2
    w_slow_tau_s: float = 10.0  # augmented MCL: long-term mean likelihood
    w_fast_tau_s: float = 0.7  # and short-term
    # Outputs.
    ambiguous_below: float = 0.6  # branch confidence below this is "ambiguous"
    lost_after_s: float = 2.0  # no measurement for this long is "lost"
    max_gap_s: float = 1.0  # a step longer than this is integrated as this long (clock jump, stall)

    def __post_init__(self) -> None:
        for name, allowed in (("heading_model", HEADING_MODELS), ("motion_direction", MOTION_DIRECTIONS)):
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name} {getattr(self, name)!r}: expected one of {', '.join(allowed)}")
        for name, positive in (("child_depth_curve", False), ("box_size_curve", True)):
            knots = np.asarray(getattr(self, name), float)
            if knots.ndim != 2 or knots.shape[1] != 2 or not np.isfinite(knots).all():
                raise ValueError(f"{name}: (distance, value) pairs, finite")
            if np.any(knots[:, 1] <= 0) if positive else np.any(knots[:, 1] < 0):
                raise ValueError(f"{name}: the values must be {'> 0' if positive else '>= 0'}")
            if len(knots) == 0 or np.any(np.diff(knots[:, 0]) <= 0):
                raise ValueError(f"{name}: the distances must increase")


# --- the registration ------------------------------------------------------------------------------


# The views a clinician starts in, as the roll about the trachea of the image's axes against the
# patient's: "head" (the operator at the patient's head: the image's up is anterior, the patient's
# right on the image's right, as the simulator's operator starts) and "face" (facing the patient:
# turned half a turn). "unknown": the roll is left to the first carina.
START_VIEWS: dict[str, float | None] = {"head": 0.0, "face": math.pi, "unknown": None}


@dataclasses.dataclass(frozen=True, eq=False)
class Registration:
    """``T_map_world``: where the estimator's world (the VO's, x along the scope at the start) sits in
    the map.

    ``roll_known`` says whether the rotation about the world x axis is known to within
    ``roll_sigma_rad``. In the default registration it is known from the view the clinician
    starts in (``START_VIEWS``: bronchoscopists start with the scope held in the standard
    orientation, and a robotic scope knows its roll), to within a generous 20 degrees that the
    first carina then refines. With ``view="unknown"`` (or a map that gives no patient
    directions) it is not, and the filter spreads its particles over the whole turn, to be
    fixed at the first carina, where the two main bronchi's openings are seen; two bronchi that
    look alike from the trachea leave a mirror reading there that can take the wrong lung (seen
    on ``bench navigation``: the ``map_unknown_roll`` row).
    """

    T_map_world: np.ndarray
    roll_known: bool = False
    source: str = "default"
    roll_sigma_rad: float = 0.05  # the spread of the roll when it is known

    def __post_init__(self) -> None:
        T = np.asarray(self.T_map_world, dtype=np.float64)
        if T.shape != (4, 4) or not np.isfinite(T).all():
            raise ValueError("T_map_world must be a finite 4x4 transform")
        R = T[:3, :3]
        if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            raise ValueError("T_map_world's rotation must be a proper rotation")
        if not (math.isfinite(self.roll_sigma_rad) and self.roll_sigma_rad >= 0):
            raise ValueError("roll_sigma_rad must be finite and non-negative")
        object.__setattr__(self, "T_map_world", T)

    @classmethod
    def default(
        cls, airway: AirwayMap, entry_mm: float = 5.0, view: str = "head", roll_sigma_rad: float = 0.35
    ) -> Registration:
        """The clinician's start: just inside the trachea (``entry_mm`` past its first centreline point),
        looking down it, in ``view`` (a ``START_VIEWS`` key). World x is the trachea's tangent there;
        world y is the image's right at the start and world z its down (the VO's world)."""
        if view not in START_VIEWS:
            raise ValueError(f"view {view!r}: expected one of {', '.join(START_VIEWS)}")
        trachea = airway[airway.root]
        point, tangent, _r = airway.point_at(trachea.id, entry_mm)
        tangent = np.asarray(tangent, float) / np.linalg.norm(tangent)
        T = np.eye(4)
        T[:3, 3] = point
        roll = START_VIEWS[view]
        right = airway.patient_right() if roll is not None else None
        if right is not None:
            right = right - (right @ tangent) * tangent
            right = right / np.linalg.norm(right) if np.linalg.norm(right) > 1e-6 else None
        if right is None:
            if roll is not None:
                log.warning("airway map %s gives no patient directions: the start roll is left open", airway)
            e1, e2 = orthonormal_frame(tangent)
            T[:3, :3] = np.column_stack([tangent, e1, e2])
            return cls(T, roll_known=False, source="default (roll unknown)")
        # Image right = the patient's right, image down = posterior (= tangent x right, the trachea
        # running inferior), then turned by the view's roll about the trachea.
        assert roll is not None  # a right direction is only looked up for a view with a roll
        e1, e2 = right, np.cross(tangent, right)
        c, s = math.cos(roll), math.sin(roll)
        T[:3, :3] = np.column_stack([tangent, c * e1 + s * e2, -s * e1 + c * e2])
        return cls(T, roll_known=True, source=f"default ({view} view)", roll_sigma_rad=roll_sigma_rad)

    @classmethod
    def from_point_pairs(cls, world_pts: np.ndarray, map_pts: np.ndarray) -> Registration:
        """The rigid transform that best maps ``world_pts`` onto ``map_pts`` (Kabsch/Umeyama, >= 3 pairs)."""
        w = np.asarray(world_pts, dtype=np.float64)
        m = np.asarray(map_pts, dtype=np.float64)
        if w.shape != m.shape or w.ndim != 2 or w.shape[1] != 3 or len(w) < 3:
            raise ValueError(f"need two (N>=3, 3) point arrays, got {w.shape} and {m.shape}")
        if not (np.isfinite(w).all() and np.isfinite(m).all()):
            raise ValueError("point pairs must be finite")
        mu_w, mu_m = w.mean(0), m.mean(0)
        U, S, Vt = np.linalg.svd((m - mu_m).T @ (w - mu_w))
        if S[1] < 1e-9 * max(S[0], 1e-12):
            raise ValueError("point pairs are collinear: a rotation about their line is undetermined")
        D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U) * np.linalg.det(Vt)) or 1.0])
        R = U @ D @ Vt
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, mu_m - R @ mu_w
        return cls(T, roll_known=True, source="point pairs")

    def apply(self, T_world_x: np.ndarray) -> np.ndarray:
        """``T_map_x = T_map_world T_world_x`` for one (4, 4) or many (N, 4, 4) poses."""
        return self.T_map_world @ np.asarray(T_world_x, dtype=np.float64)


# --- the map, compiled into flat arrays --------------------------------------------------------------


def opening_depth_radii(config: MapLocaliserConfig, to_end_radii: np.ndarray | float) -> np.ndarray:
    """How many child radii into a child its opening's centre is seen from this many parent radii
    before the parent's end (``MapLocaliserConfig.child_depth_curve``)."""
    return _on_curve(config.child_depth_curve, to_end_radii)


def box_size_gain(config: MapLocaliserConfig, to_end_radii: np.ndarray | float) -> np.ndarray:
    """How much larger a lumen's box is than its opening's atan(r / D), this many parent radii before
    the parent's end (``MapLocaliserConfig.box_size_curve``)."""
    return _on_curve(config.box_size_curve, to_end_radii)


def _shortest_turns(
    frm: np.ndarray, to: np.ndarray, max_rad: float = math.pi, share: float = 1.0
) -> np.ndarray:
    """The rotations (N,3,3) that take each unit vector of ``frm`` onto ``to`` about their common
    normal, or ``share`` of the way; a pair further apart than ``max_rad`` is left unturned."""
    axis = np.cross(frm, to)
    sin = np.linalg.norm(axis, axis=1)
    ang = np.arctan2(sin, np.einsum("ij,ij->i", frm, to))
    ang = np.where(ang <= max_rad, share * ang, 0.0)
    return Rotation.from_rotvec(axis / np.maximum(sin, 1e-12)[:, None] * ang[:, None]).as_matrix()


def _on_curve(knots: tuple[tuple[float, float], ...], x: np.ndarray | float) -> np.ndarray:
    """A config curve's (x, value) knots, linear between them and held at the ends."""
    k = np.asarray(knots, float)
    return np.interp(np.asarray(x, float), k[:, 0], k[:, 1])


class _Geometry:
    """The map's branches as flat arrays, for vectorised queries over particles on different branches."""

    def __init__(self, airway: AirwayMap, config: MapLocaliserConfig) -> None:
        branches = list(airway.branches)
        self.ids = np.array([b.id for b in branches], np.int64)
        self.index = {int(b.id): i for i, b in enumerate(branches)}
        n = len(branches)
        self.n = n
        self.length = np.array([max(b.length_mm, 1e-3) for b in branches])
        self.parent = np.array([self.index[b.parent] if b.parent is not None else -1 for b in branches])
        kmax = max(1, max(len(b.children) for b in branches))
        self.kmax = kmax
        self.children = np.full((n, kmax), -1, np.int64)
        for i, b in enumerate(branches):
            for k, c in enumerate(b.children):
                self.children[i, k] = self.index[c]
        self.n_children = (self.children >= 0).sum(1)
        # Polylines, concatenated; a point's key (branch index * BIG + arc length) sorts globally.
        self.big = float(self.length.max() + 10.0)
        pts, arc, rad, owner = [], [], [], []
        self.offset = np.zeros(n, np.int64)
        self.count = np.zeros(n, np.int64)
        total = 0
        for i, b in enumerate(branches):
            p = np.asarray(b.points_mm, float)
            a = np.asarray(b.arc_mm, float)
            self.offset[i], self.count[i] = total, len(p)
            total += len(p)
            pts.append(p)
            arc.append(a)
            rad.append(np.asarray(b.radii_mm, float))
            owner.append(np.full(len(p), i))
        self.pts = np.concatenate(pts)
        self.arc = np.concatenate(arc)
        self.rad = np.concatenate(rad)
        owners = np.concatenate(owner)
        self.key = owners * self.big + self.arc
        seg = np.diff(self.pts, axis=0)
        seg = np.vstack([seg, seg[-1:]])
        # The last point of each branch takes the tangent of the segment before it.
        last = self.offset + self.count - 1
        seg[last] = seg[last - 1]
        self.tan = seg / np.maximum(np.linalg.norm(seg, axis=1, keepdims=True), 1e-12)
        self.end = self.pts[last]
        self.end_radius = self.rad[last]
        self.start_radius = self.rad[self.offset]
        # The child's arc length nearest its parent's end (a child starts a little before its
        # parent's end): where the child's opening is modelled from.
        self.entry_s = np.zeros(n)
        for i in range(n):
            p = self.parent[i]
            if p >= 0:
                self.entry_s[i] = float(np.clip(self._project(i, self.end[p]), 0.0, self.length[i]))
        # The parent's arc length where a child's start lies: backing out of the child's start, a
        # particle lands there.
        self.exit_s = np.zeros(n)
        for i in range(n):
            p = self.parent[i]
            if p >= 0:
                self.exit_s[i] = float(
                    np.clip(self._project(p, self.pts[self.offset[i]]), 0.0, self.length[p])
                )
        # Where a particle leaves a branch for a child: where its children start, which in a CT's
        # centreline (and the sim's tree) is before the branch's own end, as the lumen widens into
        # the bifurcation. From there on the view is the child's: on bench navigation, particles
        # at the truth's pose in the parent's last half radius fitted the frames worse than ones
        # 2 to 4 mm further on, in the child (by 0.8 in log-likelihood, mean over 13 procedures),
        # and the estimate ran ahead there (+2.9 mm along the airway within 3 mm of a branch end).
        # The particle lands on the child at that same point, so its place is continuous; crossing
        # at the branch's end instead put it up to 3.5 mm sideways (at the main carina). Each child
        # is entered from its own start (exit_s): a map's children need not all start at one point.
        self.split_s = self.length.copy()  # where the first of a branch's children starts
        for i in range(n):
            kids = self.children[i][self.children[i] >= 0]
            if len(kids):
                self.split_s[i] = min(self.exit_s[c] for c in kids)
        self.split_entry_s = np.zeros(n)  # the child's arc length at its start's point on the parent
        for i in range(n):
            p = self.parent[i]
            if p >= 0:
                split_point = self.at(np.array([p]), np.array([self.exit_s[i]]))[0][0]
                self.split_entry_s[i] = float(np.clip(self._project(i, split_point), 0.0, self.length[i]))
        # The report's boundary between a parent and each child: the plane through the parent's end
        # that bisects the bend from the parent's last direction to the child's first one beyond
        # that end (see MapLocaliser._before_bend); its normal points into the child.
        self.bend_normal = np.zeros((n, 3))
        for i in range(n):
            p = self.parent[i]
            if p < 0:
                continue
            a, c = self.offset[i], self.count[i]
            k = min(int(np.searchsorted(self.arc[a : a + c], self.entry_s[i], side="right")), c - 1)
            out = self.pts[a + k] - self.end[p]
            out = out / max(float(np.linalg.norm(out)), 1e-9)
            normal = self.tan[last[p]] + out
            self.bend_normal[i] = normal / max(float(np.linalg.norm(normal)), 1e-9)
        # What a particle sees: each child's opening (a point some radii into the child) and,
        # without children in view, its own branch's far lumen.
        self.child_target = np.zeros((n, kmax, 3))
        self.child_dir = np.zeros((n, kmax, 3))
        self.child_entry = np.zeros((n, kmax, 3))  # the child's centreline point at the parent's end
        self.child_radius = np.ones((n, kmax))
        for i in range(n):
            for k in range(kmax):
                c = self.children[i, k]
                if c < 0:
                    continue
                s_c = min(self.length[c], self.entry_s[c] + config.child_depth_radii * self.start_radius[c])
                self.child_target[i, k] = self.at(np.array([c]), np.array([s_c]))[0][0]
                d = self.end[c] - self.pts[self.offset[c]]
                self.child_dir[i, k] = d / max(np.linalg.norm(d), 1e-9)
                self.child_entry[i, k] = self.at(np.array([c]), np.array([self.entry_s[c]]))[0][0]
                self.child_radius[i, k] = self.start_radius[c]
        end_tan = self.tan[last]
        self.far_target = self.end + config.far_depth_radii * self.end_radius[:, None] * end_tan

    def _project(self, i: int, point: np.ndarray) -> float:
        a, c = self.offset[i], self.count[i]
        p = self.pts[a : a + c]
        arc = self.arc[a : a + c]
        best, best_s = np.inf, 0.0
        for k in range(c - 1):
            d = p[k + 1] - p[k]
            L2 = float(d @ d)
            t = 0.0 if L2 <= 0 else float(np.clip((point - p[k]) @ d / L2, 0.0, 1.0))
            dist = float(np.linalg.norm(p[k] + t * d - point))
            if dist < best:
                best, best_s = dist, arc[k] + t * (arc[k + 1] - arc[k])
        return best_s

    def at(self, b: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(points (N,3), tangents (N,3), radii (N,)) at arc length s on branch index b (s clamped)."""
        s = np.clip(s, 0.0, self.length[b])
        j = np.searchsorted(self.key, b * self.big + s, side="right") - 1
        j = np.clip(j, self.offset[b], self.offset[b] + self.count[b] - 2)
        seg = np.maximum(self.arc[j + 1] - self.arc[j], 1e-12)
        t = ((s - self.arc[j]) / seg)[:, None]
        points = self.pts[j] + t * (self.pts[j + 1] - self.pts[j])
        radii = self.rad[j] + t[:, 0] * (self.rad[j + 1] - self.rad[j])
        return points, self.tan[j], radii

    def neighbourhood(self, i: int, depth: int = 2) -> list[int]:
        """Branch indices near ``i``: itself, its parent, siblings, and descendants ``depth`` deep."""
        out = {i}
        p = self.parent[i]
        if p >= 0:
            out.add(int(p))
            out.update(int(c) for c in self.children[p] if c >= 0)
        frontier = [i]
        for _ in range(depth):
            nxt = [int(c) for f in frontier for c in self.children[f] if c >= 0]
            out.update(nxt)
            frontier = nxt
        return sorted(out)


# --- the estimate ------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class MapEstimate:
    """The map-aided estimate of one frame."""

    t_s: float
    T_map_cam: np.ndarray  # (4, 4) the camera in the map frame, mm
    branch_id: int  # the map branch holding most of the probability
    label: str  # its anatomical label
    lobe: str
    generation: int
    s_mm: float  # distance along that branch from its start, mm
    confidence: float  # 0..1: the probability mass on branch_id
    runner_up_id: int | None  # the next most probable branch, if any holds mass
    runner_up_confidence: float
    top3: tuple[tuple[int, float], ...]  # ((branch id, probability), ...), most probable first
    status: Status  # "ok", "ambiguous" (confidence < ambiguous_below) or "lost" (no measurement lately)
    n_eff: float  # effective number of particles, after this step's weighting

    @property
    def position_mm(self) -> np.ndarray:
        return self.T_map_cam[:3, 3]


def _finite_or_none(x: np.ndarray | None, shape: tuple[int, ...]) -> np.ndarray | None:
    if x is None:
        return None
    a = np.asarray(x, dtype=np.float64)
    if a.shape != shape or not np.isfinite(a).all():
        return None
    return a


def _rng_state(rng: np.random.Generator) -> dict:
    st = rng.bit_generator.state
    return {
        "bit_generator": st["bit_generator"],
        "state": str(st["state"]["state"]),
        "inc": str(st["state"]["inc"]),
        "has_uint32": int(st["has_uint32"]),
        "uinteger": int(st["uinteger"]),
    }


def _rng_from_state(d: dict) -> np.random.Generator:
    rng = np.random.Generator(np.random.PCG64())
    rng.bit_generator.state = {
        "bit_generator": d["bit_generator"],
        "state": {"state": int(d["state"]), "inc": int(d["inc"])},
        "has_uint32": int(d["has_uint32"]),
        "uinteger": int(d["uinteger"]),
    }
    return rng


class MapLocaliser:
    """``update(...) -> MapEstimate`` once per frame: a particle filter over the airway map.

    ``update(t_s, T_world_cam_vo, d_cam, rays_cam, track_ids, ray_weights, speed_mm_s, vo_inliers)``
    never sees the truth: its inputs are the VO's pose (drifting, unknown scale), the
    vanishing-point heading and the lumens' rays of the same frame, and the looming cue's metric
    insertion speed.

    Hypotheses (PANS-style, Tian et al. 2024). Each particle is a tip

    - on a branch ``b`` at arc length ``s`` (mm) along its centreline, moving at
      ``v`` (mm/s, along the airway; kept so that a blackout spreads the cloud as
      the operator's speed would, not as a random walk);
    - off the centreline by ``o`` (mm, map frame, perpendicular to the local tangent);
    - with its own registration ``R_map_world``, the rotation from the VO's world to
      the map. The camera's orientation in the map is ``R_map_world R_world_cam(VO)``,
      so the VO's frame-to-frame rotation carries each hypothesis exactly and its
      drift (and the roll about the trachea that nobody knows at the start) is what
      the particles' spread of ``R_map_world`` covers.

    Motion. By the looming speed (the VO's translation has no metric scale), divided by each
    particle's own scale ``kappa`` of the cue (the depth network's scale is off, see
    ``kappa_sigma_log``; the map's carinas observe it), along the particle's camera axis in the map
    (the tip moves along its axis, the paper's ``p' = v d``; the VO's translation direction, rotated
    by ``R_map_world``, is the ``motion_direction="vo"`` option and was noisier). The part across the
    airway moves ``o``. When the looming cue is missing each particle's speed relaxes toward the
    cue's recent mean (``speed_memory_s``). Past the point where a branch's children start (before
    its end, as in a CT's centreline) a particle goes into one of its children, drawn
    with a probability that favours the child whose direction the measured heading points
    along, so the cloud splits over the children and the measurements decide; backing out
    of a branch's start it goes back to the parent. A particle in a child that has not yet
    passed the plane bisecting the centreline's bend at its parent's end is reported in the parent.

    Weights, each a robust likelihood (a floor, so one wrong detection never wipes out
    the truth):

    (a) the heading: the measured vanishing direction, rotated into the map with the
        particle's orientation, against the direction the particle would see: its
        branch's far end, or, near a bifurcation, the weighted mean of the children's
        openings that the measured rays are read as (the heading is the same mean of the
        rays, so a missed opening must not pull the prediction). This anchors the
        orientation the VO lets drift;
    (b) the lumens: each measured ray against the nearest predicted opening, and their
        number against the number predicted (two children near a carina, one far lumen
        in mid-branch); a track id that the filter has tied to one child (while both
        openings were seen, the consensus matched it) votes for that child once the
        scope is in it: the child entered is the one whose lumen the scope went into;
    (c) the wall: a hypothesis outside the lumen is pushed back to the wall, as the real
        wall stops the real tip.

    Relocalisation: when no measurement has come for ``blind_after_s``, the particles
    coast on their own speeds (so they spread), their cameras turning with their airway
    (``blind_turn_share``), and when measurements come back a share
    of them is re-drawn around the last confident estimate and along its neighbouring
    branches (parent, siblings, children, grandchildren); the same happens when the
    measurements fit the particles much worse than they have been fitting (the
    short-term mean likelihood falls well below the long-term one, as in augmented MCL).

    Breathing moves the airway and the tip together, so the camera's view of the airway
    does not change with it; the map (the CT, one breath-hold) does not move. Scored in
    the map frame, there is nothing to undo; the likelihood widths (rays to within about
    8 degrees, the wall a soft limit) leave room for a map that differs from the airway
    by a few mm, as a deformed airway does.

    Conventions: mm, rad, s; the camera is OpenCV's (z forward); ``T_map_cam`` maps
    camera coordinates into the map; the VO's world is the paper's frame, x along the
    scope at the start (``VoPose.T_world_cam``).
    """

    def __init__(
        self,
        airway: AirwayMap,
        config: MapLocaliserConfig = MapLocaliserConfig(),
        registration: Registration | None = None,
        seed: int = 0,
    ) -> None:
        self.airway = airway
        self.config = config
        self.registration = registration or Registration.default(
            airway, config.start_s_mm, config.start_view, config.start_roll_sigma_rad
        )
        self.geo = _Geometry(airway, config)
        self.rng = np.random.default_rng(seed)
        self._init_particles()
        self.t_s: float | None = None
        self.last_measured_s: float | None = None  # observer time of the last step with any measurement
        self.R_world_cam_vo: np.ndarray | None = None  # the VO's last orientation
        self.p_world_vo: np.ndarray | None = None  # and position (VO units)
        self.vo_continuous = False  # whether the last step had the VO's pose (so this step's is a step)
        self.vo_held = False  # whether this step's VO rotation was not believed (a gap or a jump)
        self.vo_scale = math.nan  # mm per VO unit, learnt from frames with both cues
        self.recent_speed = math.nan  # the looming cue's recent mean (see speed_memory_s)
        self.w_slow = math.nan
        self.w_fast = math.nan
        self.blind = False  # whether the last steps were a blackout
        self.reinjections = 0  # times the fit collapsed and particles were re-drawn
        self.track_child: dict[int, int] = {}  # SORT track id -> child branch index it was matched to
        self.confident_branch = int(self.geo.index[airway.root])  # last branch held with confidence
        self.latest: MapEstimate | None = None
        self.n_eff = float(config.n_particles)

    # --- particles ---------------------------------------------------------------------------

    def _init_particles(self) -> None:
        c, n, rng = self.config, self.config.n_particles, self.rng
        reg = self.registration
        origin = reg.T_map_world[:3, 3]
        b0, s0, _ = self.airway.nearest(origin[None])
        b_idx = self.geo.index[int(b0[0])]
        self.b = np.full(n, b_idx, np.int64)
        self.s = np.clip(s0[0] + rng.normal(0.0, c.start_s_sigma_mm, n), 0.0, self.geo.length[b_idx])
        self.v = np.zeros(n)
        self.log_kappa = rng.normal(0.0, c.kappa_sigma_log, n)
        _, tan, rad = self.geo.at(self.b, self.s)
        self.o = self._perpendicular(rng.normal(0.0, c.start_offset_frac * rad[0] / 2, (n, 3)), tan)
        # R_map_world: the registration, rolled about the world x axis (unknown roll) and tilted a little.
        roll = (
            rng.uniform(-math.pi, math.pi, n)
            if not reg.roll_known
            else rng.normal(0.0, reg.roll_sigma_rad, n)
        )
        rotvec = np.zeros((n, 3))
        rotvec[:, 0] = roll
        tilt = rng.normal(0.0, c.start_tilt_rad, (n, 2))
        R_roll = Rotation.from_rotvec(rotvec).as_matrix()
        R_tilt = Rotation.from_rotvec(np.column_stack([np.zeros(n), tilt])).as_matrix()
        self.R = reg.T_map_world[:3, :3][None] @ R_tilt @ R_roll
        self.logw = np.full(n, -math.log(n))

    @staticmethod
    def _perpendicular(o: np.ndarray, tan: np.ndarray) -> np.ndarray:
        return o - np.einsum("ij,ij->i", o, tan)[:, None] * tan

    # --- the step ------------------------------------------------------------------------------

    def update(
        self,
        t_s: float,
        T_world_cam_vo: np.ndarray | None,
        d_cam: np.ndarray | None,
        rays_cam: np.ndarray,
        track_ids: np.ndarray,
        ray_weights: np.ndarray,
        speed_mm_s: float | None,
        vo_inliers: int | None = None,
        ray_half_angles: np.ndarray | None = None,
    ) -> MapEstimate:
        """One frame: propagate by the VO and the looming speed, weight by the heading, lumens and wall.

        ``vo_inliers``: the VO's RANSAC inliers on this step (``VoPose.n_inliers``), None when unknown;
        a step on few of them counts as a gap for the orientation (see ``vo_weak_inliers``).
        ``ray_half_angles``: each lumen box's angular half-extent (``Heading.half_angles_rad``), None
        when the producer gives none (see ``box_size_power``).
        """
        c = self.config
        t_s = float(t_s)
        if not math.isfinite(t_s):
            t_s = self.t_s if self.t_s is not None else 0.0
        dt = 0.0 if self.t_s is None else float(np.clip(t_s - self.t_s, 0.0, c.max_gap_s))
        self.t_s = t_s if self.t_s is None else max(self.t_s, t_s)

        T_vo = _finite_or_none(T_world_cam_vo, (4, 4))
        d = _finite_or_none(d_cam, (3,))
        if d is not None:
            nrm = np.linalg.norm(d)
            d = d / nrm if nrm > 1e-9 and d[2] > 0 else None
        rays, ids, weights, sizes = self._clean_rays(rays_cam, track_ids, ray_weights, ray_half_angles)
        speed = None
        if speed_mm_s is not None and math.isfinite(float(speed_mm_s)) and abs(float(speed_mm_s)) < 200.0:
            speed = float(speed_mm_s)
        measured = T_vo is not None or d is not None or len(rays) > 0 or speed is not None
        if self.last_measured_s is None and measured:
            self.last_measured_s = t_s
        gap = t_s - (self.last_measured_s if self.last_measured_s is not None else t_s)

        self._propagate(dt, T_vo, d, speed)
        if measured:
            if self.blind or gap > c.blind_after_s:
                self._reinject(c.reinject_after_blind, spread_s=True)
            self.blind = False
            self.last_measured_s = t_s
            if d is not None:
                # The orientation is least certain just after the VO's gap or jump, or a step it made
                # on few inliers.
                weak = vo_inliers is not None and T_vo is not None and vo_inliers < c.vo_weak_inliers
                if self.vo_held or weak:
                    self._turn_toward_heading(d, c.heading_reset_after_gap, c.heading_reset_after_gap_max_rad)
                else:
                    self._turn_toward_heading(d, c.heading_reset_per_s * dt, c.heading_reset_max_rad)
            self._weight(dt, d, rays, ids, weights, sizes)
        elif gap > c.blind_after_s:
            self.blind = True
        self._clamp_to_wall()
        estimate = self._estimate(t_s, measured or gap <= c.lost_after_s)
        self._learn_tracks(d, rays, ids, estimate)
        if self.n_eff < c.resample_below * c.n_particles:
            self._resample()
        self.latest = estimate
        return estimate

    @staticmethod
    def _clean_rays(
        rays_cam, track_ids, ray_weights, half_angles=None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        try:
            rays = np.asarray(rays_cam, dtype=np.float64).reshape(-1, 3)
            ids = np.asarray(track_ids, dtype=np.int64).reshape(-1)
            w = np.asarray(ray_weights, dtype=np.float64).reshape(-1)
            size = np.asarray(half_angles if half_angles is not None else [], dtype=np.float64).reshape(-1)
        except (ValueError, TypeError):
            return np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros(0), np.zeros(0)
        if len(ids) != len(rays):
            ids = np.full(len(rays), -1, np.int64)
        if len(w) != len(rays):  # no weights: no lumen depths (NaN), the rays still count
            w = np.full(len(rays), np.nan)
        if len(size) != len(rays):  # no sizes: no size term, the rays still count
            size = np.full(len(rays), np.nan)
        size = np.where(np.isfinite(size) & (size > 0) & (size < math.pi / 2), size, np.nan)
        norm = np.linalg.norm(rays, axis=1)
        ok = np.isfinite(rays).all(1) & (norm > 1e-9)
        rays = rays[ok] / norm[ok, None]
        ok2 = rays[:, 2] > 0  # a ray through the image looks forward
        return rays[ok2], ids[ok][ok2], w[ok][ok2], size[ok][ok2]

    def _propagate(
        self, dt: float, T_vo: np.ndarray | None, d: np.ndarray | None, speed: float | None
    ) -> None:
        c, rng, n = self.config, self.rng, self.config.n_particles
        # The VO's step, in its world: rotation carried (with noise that grows with the turn), translation
        # as a direction; a step it did not track, or an implausible turn, is not believed (see config).
        step_world = None
        vo_ok = T_vo is not None
        turn_sigma, hold = 0.0, False
        if T_vo is not None:
            if self.R_world_cam_vo is not None:
                dR = self.R_world_cam_vo.T @ T_vo[:3, :3]
                turn = rotation_angle(dR)
                hold = not self.vo_continuous or turn > c.vo_max_turn_rad_s * max(dt, 1.0 / 30.0)
                if hold:
                    # Each particle's camera stays where it was: R_map_world R_old = R'_map_world R_new.
                    self.R = self.R @ (self.R_world_cam_vo @ T_vo[:3, :3].T)
                else:
                    turn_sigma = c.rot_turn_frac * turn
                    if self.p_world_vo is not None:
                        step_world = T_vo[:3, 3] - self.p_world_vo
            self.R_world_cam_vo = T_vo[:3, :3].copy()
            self.p_world_vo = T_vo[:3, 3].copy()
        self.vo_continuous = vo_ok
        self.vo_held = hold
        if dt <= 0:
            return
        R_vo = self.R_world_cam_vo if self.R_world_cam_vo is not None else self._R_vo_start()
        self.log_kappa = self.log_kappa + rng.normal(0.0, c.kappa_walk_log * math.sqrt(dt), n)
        # Orientation noise of each particle's registration.
        walk = (c.rot_walk_rad if vo_ok and not hold else c.rot_walk_blind_rad) * math.sqrt(dt)
        sig = math.hypot(walk, turn_sigma)
        self.R = self.R @ Rotation.from_rotvec(rng.normal(0.0, sig, (n, 3))).as_matrix()
        forward_map = self.R @ R_vo[:, 2]  # each particle's camera axis in the map (N, 3)
        # Speed: the looming cue (metric, signed along the optical axis).
        cam_step = None if step_world is None else float(step_world @ R_vo[:, 2])
        memory = min(1.0, dt / c.speed_memory_s) if c.speed_memory_s > 0 else 0.0
        if speed is not None:
            # The mm per VO unit (for the refined registration's origin), learnt from steps with both.
            if cam_step is not None and abs(cam_step) > 1e-6 and abs(speed) * dt > 0.3:
                ratio = abs(speed * dt / cam_step)
                if 0.01 < ratio < 100:
                    lr = math.log(ratio)
                    self.vo_scale = lr if math.isnan(self.vo_scale) else 0.95 * self.vo_scale + 0.05 * lr
            recent = self.recent_speed
            self.recent_speed = speed if math.isnan(recent) else recent + memory * (speed - recent)
            sd = c.speed_sigma_frac * abs(speed) + c.speed_sigma_mm_s
            self.v = (speed + rng.normal(0.0, sd, n)) * np.exp(-self.log_kappa)
        else:  # no cue: toward the cue's recent mean (see speed_memory_s), wandering
            v = self.v
            if not math.isnan(self.recent_speed):
                v = v + memory * (self.recent_speed * np.exp(-self.log_kappa) - v)
            walk = c.speed_walk_mm_s2 * math.sqrt(dt)
            self.v = np.clip(
                v + rng.normal(0.0, walk, n), -1.5 * c.blind_speed_mm_s, 2.5 * c.blind_speed_mm_s
            )
        # Direction: the VO's translation direction, turned into the map by each particle (its part
        # across the airway moves the offset); without one, the camera's axis.
        direction = forward_map
        if step_world is not None and c.motion_direction == "vo":
            norm = float(np.linalg.norm(step_world))
            if norm > 1e-9:
                u = self.R @ (step_world / norm)
                along = np.einsum("ij,ij->i", u, forward_map)
                # Signed by the cue: the looming speed says in or out, the VO says which way across.
                u = u * np.sign(along + 1e-12)[:, None]
                direction = u / np.maximum(np.abs(along), 0.5)[:, None]
        move = (self.v * dt)[:, None] * direction
        _, tan, _ = self.geo.at(self.b, self.s)
        ds = np.einsum("ij,ij->i", move, tan)
        self.o = (
            self.o + (move - ds[:, None] * tan) + rng.normal(0.0, c.offset_walk_mm * math.sqrt(dt), (n, 3))
        )
        self.s = self.s + ds
        # A few particles a second jump along the airway. The speed cues fail for seconds at a time
        # (seen: the looming cue at or below zero while the scope goes on at 5 mm/s through a carina),
        # and a cloud that only follows them never reaches where the scope went, however much better
        # that place fits (seen: +1.5 log-likelihood a frame for 7 s). The jumps keep a few particles
        # there; the weights then decide.
        jump = rng.random(n) < min(1.0, c.jump_per_s * dt)
        self.s[jump] += rng.normal(0.0, c.jump_sigma_mm, int(jump.sum()))
        self._cross_branches(d, forward_map)
        tan_before = tan
        _, tan, _ = self.geo.at(self.b, self.s)
        if not vo_ok and c.blind_turn_share > 0:  # no VO rotation: turn with the airway (see config)
            self.R = _shortest_turns(tan_before, tan, share=c.blind_turn_share) @ self.R
        self.o = self._perpendicular(self.o, tan)

    def _R_vo_start(self) -> np.ndarray:
        # Before the VO's first pose: the VO's own start, the camera looking down world x.
        return np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])

    def _cross_branches(self, d: np.ndarray | None, forward_map: np.ndarray) -> None:
        """Past where a branch's children start into one of them (drawn toward the heading); before a
        branch's start, back to the parent."""
        c, geo, rng = self.config, self.geo, self.rng
        for _ in range(3):  # a long step may cross more than one short branch
            kids = geo.n_children[self.b] > 0
            leaf_over = (self.s > geo.length[self.b]) & ~kids
            self.s[leaf_over] = geo.length[self.b[leaf_over]]
            go = np.flatnonzero((self.s > geo.split_s[self.b]) & kids)
            back = np.flatnonzero((self.s < 0) & (geo.parent[self.b] >= 0))
            root_under = (self.s < 0) & (geo.parent[self.b] < 0)
            self.s[root_under] = 0.0
            if len(go) == 0 and len(back) == 0:
                return
            if len(go):
                b = self.b[go]
                look = forward_map[go] if d is None else np.einsum("nij,j->ni", self._R_map_cam()[go], d)
                dirs = geo.child_dir[b]  # (n, K, 3)
                score = c.child_choice_kappa * np.einsum("nkj,nj->nk", dirs, look)
                kids_b = geo.children[b]
                # Only children that start at or before the particle (the first always does).
                valid = (kids_b >= 0) & (geo.exit_s[np.maximum(kids_b, 0)] <= self.s[go][:, None])
                score = np.where(valid, score, -np.inf)
                p = np.exp(score - score.max(1, keepdims=True))
                p /= p.sum(1, keepdims=True)
                nk = valid.sum(1, keepdims=True)
                p = np.where(valid, (1 - c.child_choice_floor * nk) * p + c.child_choice_floor, 0.0)
                p /= p.sum(1, keepdims=True)
                pick = (rng.random(len(go))[:, None] > np.cumsum(p, 1)).sum(1)
                last_valid = valid.shape[1] - 1 - np.argmax(valid[:, ::-1], axis=1)
                pick = np.minimum(pick, last_valid)  # rounding can run past the last valid child
                child = kids_b[np.arange(len(go)), pick]
                overshoot = self.s[go] - geo.exit_s[child]
                self.b[go] = child
                self.s[go] = geo.split_entry_s[child] + overshoot
            if len(back):
                b = self.b[back]
                self.s[back] = geo.exit_s[b] + self.s[back]
                self.b[back] = geo.parent[b]

    def _R_map_cam(self) -> np.ndarray:
        R_vo = self.R_world_cam_vo if self.R_world_cam_vo is not None else self._R_vo_start()
        return self.R @ R_vo

    def _predicted(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Each particle's predicted lumens in the map: (positions (N,3), rays (N, K+1, 3), mask, p_visible,
        distances (N, K+1) mm).

        Slot 0 is the far lumen of the particle's branch; slots 1..K its children's openings.
        """
        c, geo = self.config, self.geo
        centre, _tan, _rad = geo.at(self.b, self.s)
        p = centre + self.o
        far = geo.far_target[self.b] - p
        to_end = geo.length[self.b] - self.s
        r_end = geo.end_radius[self.b]
        depth = opening_depth_radii(c, to_end / r_end)  # deeper into the child the nearer the carina
        b_ = self.b
        target = geo.child_entry[b_] + (depth[:, None] * geo.child_radius[b_])[..., None] * geo.child_dir[b_]
        kids = target - p[:, None, :]
        targets = np.concatenate([far[:, None, :], kids], axis=1)
        dist = np.linalg.norm(targets, axis=2)
        rays = targets / np.maximum(dist, 1e-6)[..., None]
        mask = np.concatenate([np.ones((len(p), 1), bool), geo.children[self.b] >= 0], axis=1)
        x = (to_end - c.visible_radii * r_end) / (c.visible_width_radii * r_end)
        p_vis = np.where(geo.n_children[self.b] > 0, 1.0 / (1.0 + np.exp(np.clip(x, -30, 30))), 0.0)
        return p, rays, mask, p_vis, dist

    def _turn_toward_heading(self, d: np.ndarray, share: float, max_rad: float) -> None:
        """Sensor resetting (Lenser and Veloso 2000) for the orientation: a few particles a second have
        their camera turned, about their own position, so that the measured heading points where they
        expect the airway ahead; the rest keep the VO's orientation.

        The VO's rotation fails in bursts (seen: 25 to 35 degrees off within two seconds of a fast
        turn, or across a re-initialisation) that no walk of the particles covers; the heading, which
        needs no history, brings such a cloud back within a few frames, and the weights then judge
        the turned particles like any other.
        """
        rng, n = self.rng, self.config.n_particles
        k = int(rng.binomial(n, min(1.0, share)))
        if k <= 0:
            return
        idx = rng.choice(n, size=k, replace=False)
        _p, pred, _mask, p_vis, _dist = self._predicted()
        # Where the particle expects the heading: its far lumen, or between its children's openings.
        kids = np.where((self.geo.children[self.b[idx]] >= 0)[..., None], pred[idx, 1:], 0.0).sum(1)
        nk = np.linalg.norm(kids, axis=1, keepdims=True)
        kids = np.where(nk > 1e-9, kids / np.maximum(nk, 1e-9), pred[idx, 0])
        want = np.where((p_vis[idx] > 0.5)[:, None], kids, pred[idx, 0])
        have = self._R_map_cam()[idx] @ d
        # Only small turns: a large one would put the particle on another reading of the view (the
        # other child's axis, a mirror roll) that the VO's orientation, not the heading, must rule out.
        turn = _shortest_turns(have, want, max_rad)
        self.R[idx] = turn @ self.R[idx]  # turned in the map, about the particle's own camera centre

    def _weight(
        self,
        dt: float,
        d: np.ndarray | None,
        rays: np.ndarray,
        ids: np.ndarray,
        ray_weights: np.ndarray,
        sizes: np.ndarray,
    ) -> None:
        c = self.config
        if d is None and len(rays) == 0:
            return
        R_mc = self._R_map_cam()
        _p, pred, mask, p_vis, pred_dist = self._predicted()
        kap_r = 1.0 / c.ray_sigma_rad**2
        kap_h = 1.0 / c.heading_sigma_rad**2
        # Two readings of what the particle sees: its far lumen alone, or its children's openings.
        loglik_far = np.zeros(len(pred))
        loglik_kids = np.zeros(len(pred))
        kid_mask = mask.copy()
        kid_mask[:, 0] = False
        n_kids = kid_mask.sum(1)
        m = len(rays)
        if m:
            rays_map = np.einsum("nij,mj->nmi", R_mc, rays)  # (N, M, 3)
            cos = np.einsum("nmi,nki->nmk", rays_map, pred)  # (N, M, K+1)
            cos_far = cos[:, :, 0]
            kid_cos = np.where(kid_mask[:, None, :], cos, -2.0)
            kid_slot = kid_cos.argmax(2)  # (N, M): the opening each ray is read as
            cos_kids = np.take_along_axis(kid_cos, kid_slot[..., None], 2)[..., 0]
            cos_kids = np.where(n_kids[:, None] > 0, cos_kids, cos_far)
            kid_slot = np.where(n_kids[:, None] > 0, kid_slot, 0)
            floor = c.ray_outlier
            temper = c.ray_power / math.sqrt(m)  # m rays of one frame are not m independent looks
            loglik_far += temper * np.log((1 - floor) * np.exp(kap_r * (cos_far - 1)) + floor).sum(1)
            loglik_kids += temper * np.log((1 - floor) * np.exp(kap_r * (cos_kids - 1)) + floor).sum(1)
            # Per-lumen cues of how far each opening is: (power, the measurement's log-likelihood
            # given what a particle expects, what it expects per slot (N, K+1)).
            distance_cues = []
            if c.lumen_depth_power > 0:
                seen = self._lumen_depths(ray_weights)
                distance_cues.append((c.lumen_depth_power, lambda e: self._depth_loglik(seen, e), pred_dist))
            if c.box_size_power > 0 and np.isfinite(sizes).any():
                distance_cues.append(
                    (
                        c.box_size_power,
                        lambda e: self._size_loglik(sizes, e),
                        self._box_half_angles(pred_dist),
                    )
                )
            for power, loglik_of, per_slot in distance_cues:
                temper_d = power / math.sqrt(m)
                loglik_far += temper_d * loglik_of(np.broadcast_to(per_slot[:, :1], kid_slot.shape))
                loglik_kids += temper_d * loglik_of(np.take_along_axis(per_slot, kid_slot, 1))
            loglik_far += math.log(self._count_p(m, 1))
            count_kids = np.array([self._count_p(m, k) for k in range(self.geo.kmax + 1)])
            loglik_kids += np.log(count_kids[np.maximum(n_kids, 1)])
        if d is not None:
            d_map = R_mc @ d
            # Predicted heading (see heading_model): the far lumen, or the children's openings. "matched":
            # the openings the measured rays are read as, weighted by the rays' own weights; "mix", or
            # with no rays: every opening, weighted as the heading weights lumens (1/depth).
            if c.heading_model == "matched" and m:
                w_rays = np.where(np.isfinite(ray_weights), ray_weights, 1.0)
                matched = np.take_along_axis(pred, kid_slot[..., None], 1)  # (N, M, 3)
                h_kids = np.einsum("m,nmi->ni", w_rays, matched)
            else:
                dist = np.linalg.norm(self.geo.child_target[self.b] - _p[:, None, :], axis=2)
                wk = np.where(kid_mask[:, 1:], 1.0 / np.maximum(dist, 1.0), 0.0)
                h_kids = np.einsum("nk,nki->ni", wk, pred[:, 1:])
            h_norm = np.linalg.norm(h_kids, axis=1)
            h_kids = np.where(h_norm[:, None] > 1e-9, h_kids / np.maximum(h_norm, 1e-9)[:, None], pred[:, 0])
            lf = kap_h * (np.einsum("ni,ni->n", d_map, pred[:, 0]) - 1)
            lk = kap_h * (np.einsum("ni,ni->n", d_map, h_kids) - 1)
            loglik_far += c.heading_power * np.log((1 - c.ray_outlier) * np.exp(lf) + c.ray_outlier)
            loglik_kids += c.heading_power * np.log((1 - c.ray_outlier) * np.exp(lk) + c.ray_outlier)
        # Mix the two readings by how likely the children are to be in view.
        a = np.log(np.maximum(1 - p_vis, 1e-12)) + loglik_far
        b = np.log(np.maximum(p_vis, 1e-12)) + loglik_kids
        mx = np.maximum(a, b)
        loglik = mx + np.log(np.exp(a - mx) + np.exp(b - mx))
        # Successive frames' errors are not independent (the same lumens, the same detector bias), so
        # each frame counts as only a part of an independent look: the filter commits over seconds.
        loglik = c.likelihood_power * loglik + self._track_votes(ids)
        self._apply(loglik, dt)

    def _lumen_depths(self, ray_weights: np.ndarray) -> np.ndarray:
        """Each lumen's median depth in its box, mm, from the heading's weight 1/(eps + median depth);
        NaN where the weight gives none."""
        w = np.asarray(ray_weights, dtype=np.float64)
        with np.errstate(divide="ignore", invalid="ignore"):
            depth = 1.0 / w
        return np.where(np.isfinite(depth) & (depth > 0.5) & (depth < 500.0), depth, np.nan)

    def _depth_loglik(self, seen_mm: np.ndarray, predicted_mm: np.ndarray) -> np.ndarray:
        """Sum over lumens of the robust log-likelihood of each box's median depth given the distance
        to the opening it is read as (N, M) -> (N,).

        A box's median depth is not the distance to the opening's centre: close to an opening the box
        holds the airway beyond it, so the median levels off at about ``lumen_depth_floor_mm`` (fitted
        on sim seeds 300, 301, 304, 309 and 318 against the truth's distances: the median depth is
        about ``sqrt(distance^2 + 14^2)``, in log within 0.15 MAD).
        """
        if np.isnan(seen_mm).all():
            return np.zeros(predicted_mm.shape[0])
        c = self.config
        model = np.sqrt(predicted_mm**2 + c.lumen_depth_floor_mm**2)
        # Symmetric in log (see lumen_depth_sigma_log for why not cheaper when deeper).
        # The particle's own scale of the depth network (see lumen_depth_kappa).
        r = np.log(seen_mm)[None, :] - np.log(model) - c.lumen_depth_kappa * self.log_kappa[:, None]
        z = r / c.lumen_depth_sigma_log
        lik = (1 - c.lumen_depth_outlier) * np.exp(-0.5 * z * z) + c.lumen_depth_outlier
        return np.where(np.isnan(z), 0.0, np.log(lik)).sum(1)

    def _box_half_angles(self, pred_dist: np.ndarray) -> np.ndarray:
        """(N, K+1) the half-angle each particle expects a box to span: its far lumen (its branch's end
        radius) and each child's opening (the child's start radius), at the distances it sees them."""
        geo = self.geo
        radius = np.concatenate([geo.end_radius[self.b][:, None], geo.child_radius[self.b]], axis=1)
        to_end = (geo.length[self.b] - self.s) / geo.end_radius[self.b]
        gain = box_size_gain(self.config, to_end)[:, None]
        return gain * np.arctan(radius / np.maximum(pred_dist, 1e-3))

    def _size_loglik(self, seen_rad: np.ndarray, expected_rad: np.ndarray) -> np.ndarray:
        """Sum over lumens of the robust log-likelihood of each box's half-angle given the expected
        one (N, M) -> (N,), log-normal: symmetric in log, like the lumen depths."""
        c = self.config
        z = (np.log(seen_rad)[None, :] - np.log(expected_rad)) / c.box_size_sigma_log
        lik = (1 - c.box_size_outlier) * np.exp(-0.5 * z * z) + c.box_size_outlier
        return np.where(np.isnan(z), 0.0, np.log(lik)).sum(1)

    def _count_p(self, m: int, k: int) -> float:
        c = self.config
        off = abs(m - k)
        return c.count_match if off == 0 else c.count_off_by_one if off == 1 else c.count_off_more

    def _track_votes(self, ids: np.ndarray) -> np.ndarray:
        """A bonus for particles in the child a still-tracked lumen was tied to, a malus for its siblings."""
        out = np.zeros(self.config.n_particles)
        if not self.track_child or len(ids) != 1:
            return out
        child = self.track_child.get(int(ids[0]))
        if child is None:
            return out
        parent = self.geo.parent[child]
        in_child = self.b == child
        # Particles in a sibling of that child (the other way at the same carina) lose the bonus.
        sibling = (self.geo.parent[self.b] == parent) & ~in_child
        out[in_child] = self.config.track_vote
        out[sibling] = -self.config.track_vote
        return out

    def _apply(self, loglik: np.ndarray, dt: float) -> None:
        c = self.config
        loglik = np.where(np.isfinite(loglik), loglik, -1e3)
        # Augmented MCL: compare the mean likelihood now with its long-term level.
        mean_lik = float(np.exp(np.logaddexp.reduce(self.logw + loglik)))
        if math.isnan(self.w_slow):
            self.w_slow = self.w_fast = mean_lik
        else:
            a_s = min(1.0, dt / c.w_slow_tau_s) if dt > 0 else 0.0
            a_f = min(1.0, dt / c.w_fast_tau_s) if dt > 0 else 0.0
            self.w_slow += a_s * (mean_lik - self.w_slow)
            self.w_fast += a_f * (mean_lik - self.w_fast)
        logw = self.logw + loglik
        self.logw = logw - np.logaddexp.reduce(logw)
        w = np.exp(self.logw)
        self.n_eff = float(1.0 / np.sum(w * w))
        if self.w_slow > 0 and self.w_fast < c.collapse_ratio * self.w_slow:
            self.reinjections += 1
            self._reinject(c.reinject_max, spread_s=False)
            self.w_fast = self.w_slow  # one re-draw per collapse: let the new particles show their fit

    def _clamp_to_wall(self) -> None:
        _, _tan, rad = self.geo.at(self.b, self.s)
        limit = np.maximum(rad - self.config.wall_margin_mm, 0.2)
        norm = np.linalg.norm(self.o, axis=1)
        over = norm > limit
        self.o[over] *= (limit[over] / norm[over])[:, None]

    def _resample(self) -> None:
        """Systematic resampling within each branch, every branch keeping its probability mass.

        A branch that holds some mass keeps at least ``min_group_share`` of the particles (each
        carrying its share of that mass), so an unlikely but possible hypothesis, such as the
        main bronchus on the other side when the roll is still open, survives until the map tells
        the two apart; plain resampling would drop it by chance within a few steps.
        """
        c, n, rng = self.config, self.config.n_particles, self.rng
        w = np.exp(self.logw)
        # Groups: branch x the half of the roll (about the registration's x axis) the particle holds,
        # so both mirror-image readings of a symmetric carina live on (see the class doc).
        R_rel = np.einsum("ji,njk->nik", self.registration.T_map_world[:3, :3], self.R)
        half = (np.abs(np.arctan2(R_rel[:, 2, 1], R_rel[:, 1, 1])) > math.pi / 2).astype(np.int64)
        if not c.group_by_roll:
            half[:] = 0
        key = self.b * 2 + half
        mass = np.bincount(key, weights=w, minlength=2 * self.geo.n)
        groups = np.flatnonzero(mass > c.min_group_mass)
        # Each group gets a floor, the rest is shared by mass (largest remainder); the floors never
        # take more than half the particles.
        floor = min(int(c.min_group_share * n), n // (2 * len(groups)))
        share = mass[groups] / mass[groups].sum() * (n - floor * len(groups))
        counts = floor + np.floor(share).astype(int)
        rest = n - counts.sum()
        counts[np.argsort(share - np.floor(share))[::-1][:rest]] += 1
        idx_all, logw_all = [], []
        for g, k in zip(groups, counts, strict=True):
            members = np.flatnonzero(key == g)
            if k <= 0 or len(members) == 0:
                continue
            wg = w[members] / w[members].sum()
            positions = (rng.random() + np.arange(k)) / k
            pick = members[np.minimum(np.searchsorted(np.cumsum(wg), positions), len(members) - 1)]
            idx_all.append(pick)
            logw_all.append(np.full(k, math.log(mass[g] / mass[groups].sum() / k)))
        idx = np.concatenate(idx_all)
        if len(idx) < n:  # groups too small to fill: top up from the whole cloud
            extra = rng.choice(n, size=n - len(idx), p=w)
            idx = np.concatenate([idx, extra])
            logw_all.append(np.log(w[extra]) - math.log(n))
        self.b, self.s, self.v, self.o, self.R = (
            self.b[idx],
            self.s[idx],
            self.v[idx],
            self.o[idx],
            self.R[idx],
        )
        self.log_kappa = self.log_kappa[idx]
        logw = np.concatenate(logw_all)
        self.logw = logw - np.logaddexp.reduce(logw)
        self.n_eff = float(1.0 / np.sum(np.exp(2 * self.logw)))

    def _reinject(self, share: float, spread_s: bool) -> None:
        """Re-draw a share of the particles around the last confident branch and its neighbours."""
        c, geo, rng, n = self.config, self.geo, self.rng, self.config.n_particles
        k = int(round(share * n))
        if k <= 0:
            return
        victims = np.argsort(self.logw)[:k]  # the least likely go
        near = np.array(geo.neighbourhood(self.confident_branch), np.int64)
        # Weighted by length, so every mm of the neighbourhood is as likely.
        lengths = geo.length[near]
        b = near[rng.choice(len(near), size=k, p=lengths / lengths.sum())]
        s = rng.uniform(0.0, 1.0, k) * geo.length[b]
        donors = rng.choice(n, size=k, p=np.exp(self.logw))  # speed, scale, orientation from the cloud
        _, tan_donor, _ = geo.at(self.b[donors], self.s[donors])
        self.b[victims], self.s[victims] = b, s
        self.v[victims] = self.v[donors]
        self.log_kappa[victims] = self.log_kappa[donors]
        _, tan, rad = geo.at(b, s)
        o = rng.normal(0.0, 0.3, (k, 3)) * rad[:, None]
        self.o[victims] = self._perpendicular(o, tan)
        # The donor's camera, turned as its branch turns into the new one (the scope looks down the
        # airway it is in), and for half of them rolled at random about the new branch: after a loss
        # the roll may be what went wrong (a mirror-image carina).
        turn = _shortest_turns(tan_donor, tan)
        roll = np.where(rng.random(k) < c.reinject_roll_share, rng.uniform(-math.pi, math.pi, k), 0.0)
        roll_m = Rotation.from_rotvec(tan * roll[:, None]).as_matrix()
        jitter = Rotation.from_rotvec(rng.normal(0.0, 0.03, (k, 3))).as_matrix()
        self.R[victims] = roll_m @ turn @ self.R[donors] @ jitter
        # A fresh particle starts at the mean weight: it must earn its place.
        self.logw[victims] = np.log(np.mean(np.exp(self.logw)))
        self.logw -= np.logaddexp.reduce(self.logw)
        if spread_s:
            self.w_slow = self.w_fast = math.nan

    def _learn_tracks(self, d, rays: np.ndarray, ids: np.ndarray, est: MapEstimate) -> None:
        """While both openings of a confident branch are seen, tie each track to the child it matches."""
        geo = self.geo
        bi = geo.index[est.branch_id]
        if est.confidence < 0.8 or geo.n_children[bi] < 2 or len(rays) < 2:
            return
        sel = self.b == bi
        if not sel.any():
            return
        w = np.exp(self.logw[sel])
        R_mc = self._R_map_cam()[sel]
        _p, pred, _mask, _pv, _dist = self._predicted()
        kids = geo.children[bi]
        kids = kids[kids >= 0]
        targets = pred[sel][:, 1 : 1 + len(kids)]  # the openings as the weights predict them
        rays_map = np.einsum("nij,mj->nmi", R_mc, rays)
        cos = np.einsum("nmi,nki->nmk", rays_map, targets)  # (n, M, K)
        votes = np.einsum("n,nmk->mk", w, (cos == cos.max(2, keepdims=True)).astype(float))
        for j, tid in enumerate(ids):
            if tid < 0:
                continue
            k = int(np.argmax(votes[j]))
            if votes[j, k] > 0.8 * w.sum():
                self.track_child[int(tid)] = int(kids[k])
        if len(self.track_child) > 64:  # old tracks: keep the newest ids
            for tid in sorted(self.track_child)[:-64]:
                del self.track_child[tid]

    # --- outputs -------------------------------------------------------------------------------

    def _estimate(self, t_s: float, recent: bool) -> MapEstimate:
        c, geo = self.config, self.geo
        w = np.exp(self.logw)
        before_end = self._before_bend()
        rb = np.where(before_end, geo.parent[self.b], self.b)
        rs = np.where(before_end, geo.exit_s[self.b] + self.s, self.s)
        mass = np.clip(np.bincount(rb, weights=w, minlength=geo.n) / max(w.sum(), 1e-300), 0.0, 1.0)
        order = np.argsort(mass)[::-1]
        top = int(order[0])
        conf = float(mass[top])
        sel = rb == top
        ws = w[sel] / max(w[sel].sum(), 1e-300)
        centre, _tan, _rad = geo.at(self.b[sel], self.s[sel])
        p = ws @ (centre + self.o[sel])
        s_mean = float(ws @ rs[sel])
        R_mc = self._R_map_cam()[sel]
        M = np.einsum("n,nij->ij", ws, R_mc)
        U, _S, Vt = np.linalg.svd(M)
        R = U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0]) @ Vt
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, p
        top3 = tuple((int(geo.ids[i]), float(mass[i])) for i in order[:3] if mass[i] > 0)
        runner = top3[1] if len(top3) > 1 else (None, 0.0)
        if conf >= 0.8:
            self.confident_branch = top
        status = "lost" if not recent else "ambiguous" if conf < c.ambiguous_below else "ok"
        b = self.airway[int(geo.ids[top])]
        return MapEstimate(
            t_s,
            T,
            int(b.id),
            b.label,
            b.lobe,
            int(b.generation),
            s_mean,
            conf,
            runner[0],
            float(runner[1]),
            top3,
            status,
            self.n_eff,
        )

    def _before_bend(self) -> np.ndarray:
        """Which particles, though already moved into a child (see _Geometry.split_s), are reported
        in its parent: those not yet past the plane through the parent's end that bisects the
        centreline's bend there (_Geometry.bend_normal). So a point is in the branch of the
        centreline segment it is nearest, with each child's centreline taken from its parent's end,
        as the branches of a centreline tree meet; that is also how the simulator labels its truth
        (by the nearest point of the route through the branches' ends, sim/trajectory.py).

        Two rules before this one named the child early or late at the true pose. The child's arc
        length past its parent's end (its centreline starts before that end, off the parent's axis)
        disagreed with the truth on 4.4 % of the frames near a carina, on the 16 simulated bench
        navigation procedures; the deeper tube (the distance to a branch's centreline less its
        radius) on 4.8 %; the bisecting plane on 0.1 % (scratch rule_floor4.py).
        """
        geo = self.geo
        parent = geo.parent[self.b]
        # Only near a child's start can a particle be short of the plane.
        near = (parent >= 0) & (self.s < geo.entry_s[self.b] + 2.0 * geo.end_radius[np.maximum(parent, 0)])
        out = np.zeros(len(self.b), bool)
        idx = np.flatnonzero(near)
        if len(idx):
            centre, _tan, _rad = geo.at(self.b[idx], self.s[idx])
            past = centre + self.o[idx] - geo.end[parent[idx]]
            out[idx] = np.einsum("ij,ij->i", past, geo.bend_normal[self.b[idx]]) <= 0.0
        return out

    def registration_estimate(self) -> Registration:
        """The registration as the filter has refined it: the particles' weighted mean ``R_map_world``
        (the roll fixed at the first carina, the VO's drift since), placed so the current estimate holds."""
        w = np.exp(self.logw)
        M = np.einsum("n,nij->ij", w, self.R)
        U, _S, Vt = np.linalg.svd(M)
        R = U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0]) @ Vt
        T = np.eye(4)
        T[:3, :3] = R
        if self.latest is not None and self.p_world_vo is not None:
            T[:3, 3] = self.latest.position_mm - R @ (
                self.p_world_vo * math.exp(np.nan_to_num(self.vo_scale))
            )
        else:
            T[:3, 3] = self.registration.T_map_world[:3, 3]
        return Registration(T, roll_known=True, source="refined")

    # --- checkpoint ----------------------------------------------------------------------------

    def state_dict(self) -> dict:
        """Everything needed to resume exactly, as lists and floats (msgpack- and JSON-friendly)."""

        def opt(a):
            return None if a is None else np.asarray(a).tolist()

        return {
            "version": 1,
            "b": self.geo.ids[self.b].tolist(),
            "s": self.s.tolist(),
            "v": self.v.tolist(),
            "log_kappa": self.log_kappa.tolist(),
            "o": self.o.tolist(),
            "R": self.R.reshape(len(self.R), 9).tolist(),
            "logw": self.logw.tolist(),
            "rng": _rng_state(self.rng),
            "t_s": self.t_s,
            "last_measured_s": self.last_measured_s,
            "R_world_cam_vo": opt(self.R_world_cam_vo),
            "p_world_vo": opt(self.p_world_vo),
            "vo_continuous": self.vo_continuous,
            "vo_scale": None if math.isnan(self.vo_scale) else self.vo_scale,
            "recent_speed": None if math.isnan(self.recent_speed) else self.recent_speed,
            "w_slow": None if math.isnan(self.w_slow) else self.w_slow,
            "w_fast": None if math.isnan(self.w_fast) else self.w_fast,
            "blind": self.blind,
            "track_child": [[int(k), int(self.geo.ids[v])] for k, v in self.track_child.items()],
            "confident_branch": int(self.geo.ids[self.confident_branch]),
            "n_eff": self.n_eff,
            "registration": {
                "T_map_world": self.registration.T_map_world.tolist(),
                "roll_known": self.registration.roll_known,
                "source": self.registration.source,
                "roll_sigma_rad": self.registration.roll_sigma_rad,
            },
        }

    @classmethod
    def from_state_dict(
        cls, airway: AirwayMap, d: dict[str, Any], config: MapLocaliserConfig = MapLocaliserConfig()
    ) -> MapLocaliser:
        """A localiser resumed from :meth:`state_dict` (with the same map and config)."""
        reg = d["registration"]
        out = cls(
            airway,
            config,
            Registration(
                np.array(reg["T_map_world"]),
                reg["roll_known"],
                reg["source"],
                reg.get("roll_sigma_rad", 0.05),
            ),
        )
        n = len(d["s"])
        if n != config.n_particles:
            raise ValueError(f"state has {n} particles, the config {config.n_particles}")
        out.b = np.array([out.geo.index[int(i)] for i in d["b"]], np.int64)
        out.s = np.array(d["s"], float)
        out.v = np.array(d["v"], float)
        out.log_kappa = np.array(d["log_kappa"], float)
        out.o = np.array(d["o"], float).reshape(n, 3)
        out.R = np.array(d["R"], float).reshape(n, 3, 3)
        out.logw = np.array(d["logw"], float)
        out.rng = _rng_from_state(d["rng"])
        out.t_s = d["t_s"]
        out.last_measured_s = d["last_measured_s"]
        out.R_world_cam_vo = None if d["R_world_cam_vo"] is None else np.array(d["R_world_cam_vo"], float)
        out.p_world_vo = None if d["p_world_vo"] is None else np.array(d["p_world_vo"], float)
        out.vo_continuous = bool(d.get("vo_continuous", out.p_world_vo is not None))
        out.vo_scale = math.nan if d["vo_scale"] is None else float(d["vo_scale"])
        recent = d.get("recent_speed")  # absent from checkpoints written before speed_memory_s
        out.recent_speed = math.nan if recent is None else float(recent)
        out.w_slow = math.nan if d["w_slow"] is None else float(d["w_slow"])
        out.w_fast = math.nan if d["w_fast"] is None else float(d["w_fast"])
        out.blind = bool(d["blind"])
        out.track_child = {int(k): out.geo.index[int(v)] for k, v in d["track_child"]}
        out.confident_branch = out.geo.index[int(d["confident_branch"])]
        out.n_eff = float(d["n_eff"])
        return out
