"""The tensor interface of every stage, declared once.

Each stage (baseline head, Sparse Dreamer step, Future Motion Planner, motion refiner,
planning refiner) is a function of named tensors. This module is the only place their
names, shapes, dtypes, meanings and coordinate frames are written down: the PyTorch
modules take and return tensors in this order, export writes these specs into the
manifest, the runtime checks sessions against them, and tests read them.

Shapes use symbolic dimensions resolved from a :class:`ModelConfig` by :func:`dims`:
``B`` batch (1 when exported), ``A`` agent slots, ``M`` map slots, ``N = A + M + 1``
instance tokens of a frame (agents, map, ego), ``D`` feature width, ``m`` cached frames,
``f`` rollout steps, ``K`` motion modes, ``T`` motion steps, ``C`` commands, ``Kp`` plan
modes, ``P`` plan steps, ``Q2`` map anchor width (2 x points), ``S`` ego status fields,
``Z`` action-condition width.

Frames: "ego(t)" is the current ego frame (x forward, y left); "ego(t+1)" the predicted
ego frame one step (0.5 s) later; "none" for features, scores, classes and masks.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

from .config import ModelConfig
from .spec import AGENT_ANCHOR_DIM

# The ego status fed to the planners (ego frame).
EGO_STATUS_FIELDS = ("vx", "vy", "ax", "ay", "yaw_rate")
# The status the planners predict.
PLAN_STATUS_FIELDS = ("vx", "vy", "yaw_rate")
# The action condition C = (ego velocity, planned trajectory of the given command, command):
# [vx, vy, x_1, y_1, ..., x_P, y_P, one-hot command].
ACTION_LAYOUT = ("velocity[2]", "trajectory[P, 2]", "command_one_hot[C]")
# The ego motion of one step: the next ego pose in the current ego frame.
EGO_MOTION_FIELDS = ("dx", "dy", "dyaw")
# A pose of a cached or future frame's ego in the current ego frame.
POSE_FIELDS = ("x", "y", "yaw")


@dataclass(frozen=True)
class TensorSpec:
    name: str
    shape: tuple  # symbolic (str) or literal (int) dimensions
    dtype: str  # numpy dtype name: float32, int64, bool
    meaning: str
    frame: str = "none"

    def resolve(self, cfg: ModelConfig, batch: int = 1) -> tuple[int, ...]:
        d = dims(cfg, batch)
        return tuple(d[s] if isinstance(s, str) else int(s) for s in self.shape)

    def to_dict(self, cfg: ModelConfig, batch: int = 1) -> dict:
        out = asdict(self)
        out["shape"] = list(self.resolve(cfg, batch))
        return out


@dataclass(frozen=True)
class StageContract:
    name: str
    summary: str
    inputs: tuple[TensorSpec, ...]
    outputs: tuple[TensorSpec, ...]

    @property
    def input_names(self) -> tuple[str, ...]:
        return tuple(t.name for t in self.inputs)

    @property
    def output_names(self) -> tuple[str, ...]:
        return tuple(t.name for t in self.outputs)


def dims(cfg: ModelConfig, batch: int = 1) -> dict[str, int]:
    """Values of the symbolic dimensions for a config."""
    return {"B": batch, "A": cfg.num_agents, "M": cfg.num_map, "N": cfg.num_instances, "D": cfg.embed_dims,
            "m": cfg.cache_frames, "f": cfg.future_steps, "K": cfg.motion_modes, "T": cfg.motion_steps,
            "C": cfg.num_commands, "Kp": cfg.plan_modes, "P": cfg.plan_steps, "Q2": 2 * cfg.map_points,
            "S": len(EGO_STATUS_FIELDS), "Z": action_dim(cfg), "AD": AGENT_ANCHOR_DIM,
            "PS": len(PLAN_STATUS_FIELDS), "E": len(EGO_MOTION_FIELDS)}


def action_dim(cfg: ModelConfig) -> int:
    return 2 + 2 * cfg.plan_steps + cfg.num_commands


def _t(name, shape, dtype, meaning, frame="none") -> TensorSpec:
    return TensorSpec(name, tuple(int(s) if s.isdigit() else s for s in shape), dtype, meaning, frame)


# --- building blocks shared by several stages ------------------------------------------

def _instances(frame: str, what: str, features: bool) -> tuple[TensorSpec, ...]:
    out = [_t("agent_anchor", "B A AD".split(), "float32", f"{what} agent boxes, SparseDrive 11-d anchors "
              "[x, y, z, log l, log w, log h, sin yaw, cos yaw, vx, vy, vz]", frame)]
    if features:
        out.append(_t("agent_feature", "B A D".split(), "float32", f"{what} agent instance features"))
    else:
        out.append(_t("agent_class", "B A".split(), "int64", "agent class index (spec.AGENT_CLASSES)"))
    out += [_t("agent_score", "B A".split(), "float32", f"{what} agent confidence in [0, 1]"),
            _t("agent_mask", "B A".split(), "bool", "True for occupied agent slots"),
            _t("map_anchor", "B M Q2".split(), "float32", f"{what} map polylines, [x0, y0, ..., x19, y19]", frame)]
    if features:
        out.append(_t("map_feature", "B M D".split(), "float32", f"{what} map instance features"))
    else:
        out.append(_t("map_class", "B M".split(), "int64", "map class index (spec.MAP_CLASSES)"))
    out += [_t("map_score", "B M".split(), "float32", f"{what} map element confidence in [0, 1]"),
            _t("map_mask", "B M".split(), "bool", "True for occupied map slots")]
    if features:
        out.append(_t("ego_feature", "B D".split(), "float32", f"{what} ego instance feature"))
    return tuple(out)


_HISTORY = (
    _t("past_feature", "B m N D".split(), "float32", "Instance Memory Queue: features of the m previous frames "
       "(agents, map, ego per frame), oldest first; slots re-associated by track id"),
    _t("past_agent_anchor", "B m A AD".split(), "float32", "cached agent anchors of the m previous frames, "
       "carried into the current ego frame on the host", "ego(t)"),
    _t("past_mask", "B m N".split(), "bool", "True where a cached token holds an instance (False: empty cache)"),
)
_STATUS = _t("ego_status", "B S".split(), "float32", f"ego status {list(EGO_STATUS_FIELDS)}", "ego(t)")
_COMMAND = _t("command", ("B",), "int64", "driving command index (spec.COMMANDS: right, left, straight)")
_FUTURE = (
    _t("future_feature", "B f N D".split(), "float32", "rollout cache: features of the f predicted frames "
       "(agents, map, ego), nearest first"),
    _t("future_mask", "B f N".split(), "bool", "True where a predicted token holds an instance"),
)


def _plan_outputs(what: str) -> tuple[TensorSpec, ...]:
    return (
        _t("plan", "B C Kp P 2".split(), "float32", f"{what} ego plans per command and mode, positions of the "
           "ego reference point every 0.5 s", "ego(t)"),
        _t("plan_score", "B C Kp".split(), "float32", f"{what} plan mode probabilities per command"),
        _t("plan_status", "B PS".split(), "float32", f"predicted ego status {list(PLAN_STATUS_FIELDS)}", "ego(t)"),
        _t("action", "B Z".split(), "float32", f"{what} action condition {list(ACTION_LAYOUT)}: the best plan mode "
           "of the given command", "ego(t)"),
    )


def _motion_outputs(what: str, note: str = "") -> tuple[TensorSpec, ...]:
    return (
        _t("motion", "B A K T 2".split(), "float32", f"{what} agent motion: future centres every 0.5 s per mode"
           + note, "ego(t)"),
        _t("motion_score", "B A K".split(), "float32", f"{what} motion mode probabilities"),
    )


_PLANNER_FEATURES = (
    _t("planner_agent_feature", "B A D".split(), "float32", "agent features after the motion planner layers"),
    _t("planner_map_feature", "B M D".split(), "float32", "map features after the motion planner layers"),
    _t("planner_ego_feature", "B D".split(), "float32", "ego feature after the motion planner layers"),
)


CONTRACTS: dict[str, StageContract] = {
    "baseline_head": StageContract(
        "baseline_head", "instance encoder + SparseDrive-style motion planner on the current frame",
        _instances("ego(t)", "current", features=False) + (_STATUS, _COMMAND) + _HISTORY,
        _PLANNER_FEATURES + _motion_outputs("baseline") + _plan_outputs("base")),
    "dreamer_step": StageContract(
        "dreamer_step", "one Sparse Dreamer step: Global Instance Alignment + SparseWorld decoder, I_t -> I_t+1",
        _instances("ego(t)", "current", features=True) + (
            _t("action", "B Z".split(), "float32", f"action condition C_t {list(ACTION_LAYOUT)}", "ego(t)"),
            _t("ego_motion", "B E".split(), "float32", f"next ego pose in this frame {list(EGO_MOTION_FIELDS)}",
               "ego(t)"),
            _t("past_feature", "B m N D".split(), "float32", "Instance Memory Queue features of the m previous "
               "frames, oldest first"),
            _t("past_mask", "B m N".split(), "bool", "True where a cached token holds an instance"),
            _t("past_time", "B m".split(), "float32", "seconds from each cached frame to now (>= 0)"),
            _t("past_pose", "B m 3".split(), "float32", f"each cached frame's ego pose {list(POSE_FIELDS)}",
               "ego(t)")),
        (_t("next_agent_anchor", "B A AD".split(), "float32", "forecast agent boxes one step ahead", "ego(t+1)"),
         _t("next_agent_feature", "B A D".split(), "float32", "forecast agent features"),
         _t("next_agent_score", "B A".split(), "float32", "forecast agent confidence in [0, 1]"),
         _t("next_map_anchor", "B M Q2".split(), "float32", "forecast map polylines", "ego(t+1)"),
         _t("next_map_feature", "B M D".split(), "float32", "forecast map features"),
         _t("next_map_score", "B M".split(), "float32", "forecast map confidence in [0, 1]"),
         _t("next_ego_feature", "B D".split(), "float32", "forecast ego feature"))),
    "future_planner": StageContract(
        "future_planner", "Future Motion Planner: the motion planner (own weights) on predicted instances; "
        "gives the next action condition (its motion head is a training-only auxiliary, not exported)",
        _instances("ego(t)", "predicted", features=True) + (_STATUS, _COMMAND) + _HISTORY,
        _PLANNER_FEATURES + _plan_outputs("future")),
    "motion_refiner": StageContract(
        "motion_refiner", "motion prediction re-run with the future instances as temporal context",
        _instances("ego(t)", "current", features=True) + (_STATUS,) + _FUTURE + (
            _t("future_agent_anchor", "B f A AD".split(), "float32", "predicted agent anchors of the f rollout "
               "steps, carried into the current ego frame on the host", "ego(t)"),),
        _motion_outputs("refined", "; with ModelConfig.forecast_mode an agent's least likely mode is its own "
                        "forecast of the rollout (the mode's probability is the learned mode's it replaced)")),
    "planning_refiner": StageContract(
        "planning_refiner", "the ego feature cross-attends the future instances, then the planning head",
        (_t("ego_feature", "B D".split(), "float32", "current ego feature (baseline head)"), _STATUS, _COMMAND)
        + _FUTURE + (_t("future_pose", "B f 3".split(), "float32", f"predicted ego poses {list(POSE_FIELDS)} "
                        "of the f rollout steps", "ego(t)"),),
        _plan_outputs("refined")),
}


def _check_unique_names() -> None:
    """ONNX graphs need distinct input and output names; fail at import if a contract breaks that."""
    for c in CONTRACTS.values():
        names = c.input_names + c.output_names
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise AssertionError(f"stage {c.name}: names used twice: {dup}")


_check_unique_names()
