"""Column contracts of the tables that flow between the tools (docs/architecture.md, "Tables and artifacts").

`frames`: one row per control tick. `labels`: one row per labelled anchor.
Vectors are fixed-size list columns so polars and pyarrow read them without copies.
"""

from __future__ import annotations

import pyarrow as pa

# Stage codes, shared by the twin, the labeller and the features.
STAGES = ("approach", "place", "closure")

# -- frames -------------------------------------------------------------------------------
FRAMES_REQUIRED: dict[str, pa.DataType] = {
    "episode_index": pa.int64(),
    "frame_index": pa.int64(),
    "timestamp": pa.float64(),
    "task_index": pa.int64(),
    "task": pa.string(),
    "state": pa.list_(pa.float32()),  # fixed size set per dataset
    "action": pa.list_(pa.float32()),  # executed action
}

# LeRobot's camera features: `observation.images.<camera>` (video or image frames, HWC RGB).
IMAGE_PREFIX = "observation.images."


def image_key(camera: str) -> str:
    return f"{IMAGE_PREFIX}{camera}"


# Optional columns -> the LeRobot feature names tried, in order, when converting.
# `cerevla-data collect` writes the first name of each list; `--map col=feature` overrides.
FEATURE_CANDIDATES: dict[str, tuple[str, ...]] = {
    "state": ("observation.state", "state", "observation.joint_pos", "observation.qpos"),
    "action": ("action", "actions", "action.joint_pos"),
    "action_nominal": ("action_nominal", "action.nominal"),
    "action_native": ("action_native", "action.native"),
    "alpha": ("alpha",),
    "plan_age": ("plan_age",),
    "chunk_id": ("chunk_id",),
    "stage": ("stage",),
    "closure_error": ("observation.closure_error", "closure_error"),
    "eef_pos": ("observation.eef_pos", "eef_pos"),
    "env_state": ("observation.environment_state", "environment_state"),
    "perception": ("observation.perception", "perception"),
    "sim_state": ("sim_state",),
    "expert_chunk": ("expert_chunk",),
    "nominal_chunk": ("nominal_chunk",),
    "seed": ("seed",),
    "success": ("next.success", "success"),
}

# Scalar-valued optional columns (LeRobot stores them with shape [1]).
FRAMES_SCALARS: dict[str, pa.DataType] = {
    "alpha": pa.float32(),
    "plan_age": pa.int32(),
    "chunk_id": pa.int32(),
    "stage": pa.int8(),
    "closure_error": pa.float32(),  # the relation's articulated-joint error (LIBERO drawers, doors, knobs)
    "seed": pa.int64(),
    "success": pa.bool_(),  # per episode: any frame's next.success
}
# Vector-valued optional columns and their element types.
FRAMES_VECTORS: dict[str, pa.DataType] = {
    "action_nominal": pa.float32(),
    "action_native": pa.float32(),
    "eef_pos": pa.float32(),
    "env_state": pa.float32(),  # the robot's view: perceived orange xyz (NaN unseen), basket goal xyz
    "perception": pa.float32(),  # the estimator's 9 features (cerevla_data.perception.orange.PERCEPTION_NAMES)
    "sim_state": pa.float64(),  # mjSTATE_INTEGRATION before the tick's action
    "expert_chunk": pa.float32(),  # flattened (chunk, action_dim)
    "nominal_chunk": pa.float32(),  # the current plan shifted to this tick, zero-padded, flattened
}

# -- labels -------------------------------------------------------------------------------
# The 21 features of xi_t, in the paper's order (the paper, section "Interval-Level Counterfactual Supervision", xi_t in R^21).
WINDOWS = (10, 25, 50)
FEATURE_NAMES: tuple[str, ...] = (
    "h1_score",
    "log_cf_relation_norm",
    "dist_obj_eef",
    "dist_obj_goal",
    "closure_error",
    "episode_progress",
    *(f"stage_progress_{w}" for w in WINDOWS),
    *(f"residual_norm_mean_{w}" for w in WINDOWS),
    *(f"cos_nominal_native_mean_{w}" for w in WINDOWS),
    *(f"alpha_mean_{w}" for w in WINDOWS),
    *(f"stage_onehot_{s}" for s in STAGES),
)
assert len(FEATURE_NAMES) == 21
# The features that read the perceived orange: NaN on an anchor where the robot's view had no orange
# (the online governor vetoes there, whatever H5 says: non-finite evidence is fail-closed).
PERCEIVED_FEATURES = ("h1_score", "log_cf_relation_norm", "dist_obj_eef", "dist_obj_goal",
                      *(f"stage_progress_{w}" for w in WINDOWS))

LABEL_KEYS: dict[str, pa.DataType] = {
    "episode_index": pa.int64(),
    "frame_index": pa.int64(),
    "stage": pa.int8(),
    "k": pa.int32(),
    "u_native": pa.float64(),
    "u_nominal": pa.float64(),
    "delta_u": pa.float64(),
    "label": pa.int8(),
}
