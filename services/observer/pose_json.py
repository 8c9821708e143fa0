"""A fused state as JSON, the one shape that ``GET /pose``, ``/trajectory`` and the live page's
frame header all use (the REST schema in ``services/observer/api.py`` describes it)."""

from __future__ import annotations

from scipy.spatial.transform import Rotation

from shared.messages import FusedState, MapPose


def pose_of(state: FusedState) -> dict:
    return {
        "seq": state.seq,
        "stamp_ns": state.stamp_ns,
        "status": state.status.value,
        "position_mm": state.p_hat.tolist(),
        "direction": state.d_hat.tolist(),
        "phi": state.phi,
        "theta": state.theta,
        "orientation_quat_xyzw": Rotation.from_matrix(state.R_world_cam).as_quat().tolist(),
        "speed_mm_s": state.v_hat,
        "kappa": state.kappa_hat,
        "map": None if state.map is None else map_view(state.map),
    }


def map_view(m: MapPose) -> dict:
    runner_up = None
    if m.runner_up_id is not None:
        runner_up = {
            "branch_id": m.runner_up_id,
            "label": m.runner_up_label,
            "confidence": m.runner_up_confidence,
        }
    return {
        "position_mm": m.T_map_cam[:3, 3].tolist(),
        "orientation_quat_xyzw": Rotation.from_matrix(m.T_map_cam[:3, :3]).as_quat().tolist(),
        "branch_id": m.branch_id,
        "label": m.label,
        "lobe": m.lobe,
        "generation": m.generation,
        "distance_along_branch_mm": m.s_mm,
        "confidence": m.confidence,
        "runner_up": runner_up,
        "status": m.status.value,
        "target_distance_mm": m.target_distance_mm,
        "target_path": m.target_path.tolist(),
    }
