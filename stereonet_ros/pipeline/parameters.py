"""The node's parameters, declared once: the node turns them into ROS descriptors, the replay
reads the same YAML file through them. ROS-free."""

from __future__ import annotations

import dataclasses
import os
import pathlib
import tempfile
from typing import Any

import yaml

from stereonet_ros.core.checkpoint import load_checkpoint, resolve_weights
from stereonet_ros.core.matcher import GUIDES
from stereonet_ros.core.model import StereoNetConfig
from stereonet_ros.core.predictor import StereoPredictor
from stereonet_ros.pipeline.messages import DEPTH_ENCODINGS


@dataclasses.dataclass(frozen=True)
class ParameterSpec:
    """One parameter: default, description, allowed values, and whether it may change at run time."""

    name: str
    default: Any
    description: str
    choices: tuple[str, ...] = ()
    integer_range: tuple[int, int] | None = None
    float_range: tuple[float, float] | None = None
    runtime_changeable: bool = False
    node_only: bool = False  # the live node's alone: the replay and the fleet read and ignore it

    @property
    def constraints(self) -> str:
        if self.choices:
            return "one of: " + ", ".join(self.choices)
        if self.integer_range:
            return f"integer in [{self.integer_range[0]}, {self.integer_range[1]}]"
        if self.float_range:
            return f"number in [{self.float_range[0]}, {self.float_range[1]}]"
        if self.name == "device":
            return "auto, cpu, cuda or cuda:N"
        return ""

    @property
    def expected_form(self) -> str:
        """What a valid value looks like, for messages: "an integer in [3, 4]", "one of: ..."."""
        kind = {bool: "true or false", int: "an integer", float: "a number", str: "a string"}[type(self.default)]
        if self.choices or self.name == "device":
            return self.constraints
        low_high = self.integer_range or self.float_range
        return f"{kind} in [{low_high[0]}, {low_high[1]}]" if low_high else kind

    def coerce(self, value: Any) -> Any:
        """An integer where a decimal is declared, as a float (YAML and `-p` write `1` for 1.0:
        rclpy would refuse it as the wrong type); every other value as it is."""
        if type(self.default) is float and isinstance(value, int) and not isinstance(value, bool):
            return float(value)
        return value

    def validate(self, value: Any) -> Any:
        """The value, type-checked like ROS does (ints accepted for floats), or ValueError naming
        the parameter, the value and the expected form."""
        value = self.coerce(value)
        if type(value) is not type(self.default):
            raise ValueError(f"parameter '{self.name}' = {value!r} is invalid: expected {self.expected_form}")
        bad = ((self.choices and value not in self.choices)
               or (self.integer_range and not self.integer_range[0] <= value <= self.integer_range[1])
               or (self.float_range and not self.float_range[0] <= value <= self.float_range[1])
               or (self.name == "device" and not _is_device(value)))
        if bad:
            raise ValueError(f"parameter '{self.name}' = {value!r} is invalid: expected {self.expected_form}")
        return value


def _is_device(value: str) -> bool:
    return value in ("auto", "cpu", "cuda") or (value.startswith("cuda:") and value[5:].isdigit())


PARAMETERS = (
    ParameterSpec("k", 3, "downsampling convolutions K: cost volume at 1/2^K", integer_range=(3, 4),
                  runtime_changeable=True),
    ParameterSpec("refinement_levels", 3, "refinement networks, 0..k (k = the paper's multi, 1 = single)",
                  integer_range=(0, 4), runtime_changeable=True),
    ParameterSpec("max_disparity", 192, "search range D in pixels", integer_range=(15, 1024), runtime_changeable=True),
    ParameterSpec("weights", "", "checkpoint path; empty = the shipped checkpoint for (k, refinement_levels)",
                  runtime_changeable=True),
    ParameterSpec("device", "auto", "inference device: auto, cpu, cuda or cuda:N"),
    ParameterSpec("precision", "auto", "inference precision: auto = bf16 on CPUs with native bf16 (AVX512-BF16/AMX), "
                  "fp16 on CUDA, else fp32", choices=("auto", "fp32", "fp16", "bf16"), runtime_changeable=True),
    ParameterSpec("compile", True, "torch.compile the network for the camera's image size (the first frame "
                  "waits for the compilation, ~10-40 s on a CPU; falls back to eager if it fails)",
                  runtime_changeable=True),
    ParameterSpec("sync", "exact", "stereo pairing: exact stamps or approximate within slop",
                  choices=("exact", "approximate")),
    ParameterSpec("slop", 0.01, "approximate sync: largest left/right stamp gap in seconds", float_range=(0.0, 1.0)),
    ParameterSpec("queue_size", 5, "unpaired images kept per side", integer_range=(1, 100)),
    ParameterSpec("qos_reliability", "auto", "input QoS reliability: auto = what the publishers offer (reliable "
                  "when all of them offer it, else best_effort; re-decided when they change), or fixed",
                  choices=("auto", "best_effort", "reliable"), node_only=True),
    ParameterSpec("image_transport", "raw", "input transport, as image_transport names it: raw (sensor_msgs/Image "
                  "on left/image_rect, right/image_rect) or compressed (CompressedImage, jpeg or png, on "
                  "left/image_rect/compressed, right/image_rect/compressed)", choices=("raw", "compressed")),
    ParameterSpec("input_bit_depth", 0, "the sensor's bits in 16-bit inputs (mono16, 16UC1, 16-bit png): they are "
                  "stretched to 16-bit full scale, so a 10- or 12-bit camera gives the depth of its 8-bit version; "
                  "0 = auto: the smallest of 10, 12, 14, 16 bits holding the largest value seen so far (never "
                  "falls; docs/inputs.md); 8-bit inputs are not touched", integer_range=(0, 16)),
    ParameterSpec("qos_depth", 5, "input and output QoS history depth", integer_range=(1, 100), node_only=True),
    ParameterSpec("rectify", False, "the inputs are raw (left/image_raw, right/image_raw with their calibrated "
                  "camera_info): undistort and rectify them before the network (maps built once per calibration); "
                  "outputs are in the rectified left frame"),
    ParameterSpec("publish_rectified", False, "with rectify: publish the rectified images on left/image_rect and "
                  "right/image_rect", runtime_changeable=True),
    ParameterSpec("input_scale", 1.0, "run the network at this fraction of the input resolution (faster, coarser); "
                  "disparity, depth and points stay at the input resolution", float_range=(0.25, 1.0),
                  runtime_changeable=True),
    ParameterSpec("guide", "sgbm", "the classical matcher beside the network: sgbm = OpenCV SGBM's confident pixels "
                  "(left-right checked, as the adaptation's teacher) are kept, its occlusion-like holes take the "
                  "background, the network fills the rest, and a hint-aware checkpoint refines with them: better "
                  "than either alone on every set measured (docs/guide.md); none = the network alone",
                  choices=GUIDES, runtime_changeable=True),
    ParameterSpec("matcher_scale", 0.0, "with the guide: the matcher runs on the images scaled by this; 0 = the "
                  "network's input_scale (at input_scale 0.5 a quarter of the matcher's work, its range still "
                  "covering the network's; docs/speed.md measures both ways); 1 = full resolution",
                  float_range=(0.0, 1.0), runtime_changeable=True),
    ParameterSpec("publish_disparity", True, "publish stereo_msgs/DisparityImage on 'disparity'",
                  runtime_changeable=True),
    ParameterSpec("publish_depth", True, "publish 'depth/image' (in depth_encoding) and 'depth/camera_info'",
                  runtime_changeable=True),
    ParameterSpec("depth_encoding", "32FC1", "'depth/image' encoding: 32FC1 = metres, NaN where invalid (REP 118); "
                  "16UC1 = millimetres, 0 where invalid or beyond 65.535 m", choices=DEPTH_ENCODINGS,
                  runtime_changeable=True),
    ParameterSpec("publish_confidence", True, "publish 'confidence' (32FC1, 0..1)", runtime_changeable=True),
    ParameterSpec("publish_points", False, "publish 'points2' (sensor_msgs/PointCloud2: organised x, y, z, rgb in "
                  "the left optical frame, NaN where invalid)", runtime_changeable=True),
    ParameterSpec("confidence_threshold", 0.0, "pixels with confidence (with the shipped weights: the probability "
                  "of an error <= 2 px) below this are invalid in disparity, depth and points (0 = off; the "
                  "confidence image is never masked)", float_range=(0.0, 1.0),
                  runtime_changeable=True),
    ParameterSpec("min_depth", 0.0, "depth below this (m) becomes NaN; 0 = no limit", float_range=(0.0, 1000.0),
                  runtime_changeable=True),
    ParameterSpec("max_depth", 0.0, "depth beyond this (m) becomes NaN; 0 = no limit", float_range=(0.0, 1000.0),
                  runtime_changeable=True),
    ParameterSpec("status_period", 5.0, "seconds between status summaries (log + '~/status')",
                  float_range=(0.1, 3600.0), node_only=True),
    ParameterSpec("inference_threads", 0, "CPU threads of the network's inference: 0 = every core, less "
                  "adapt_threads while adaptation runs on the CPU (every core again when it ends); a number is kept "
                  "as set", integer_range=(0, 256), node_only=True),
    ParameterSpec("adapt", False, "adapt the network to this camera while serving (no ground truth: SGBM's confident "
                  "pixels teach it, in a separate low-priority process); better weights are switched in and written "
                  "to adapt_output", runtime_changeable=True, node_only=True),
    ParameterSpec("adapt_output", "", "this camera's adapted weights: read at start (served when weights is empty and "
                  "the file holds this variant), written at every switch; empty = "
                  "$ROS_HOME/stereonet_ros/<node's full name>_<variant>.pt (ROS_HOME: ~/.ros when unset)",
                  node_only=True),
    ParameterSpec("adapt_frames", 24, "frames the adaptation keeps, spread over time and views (one in four held back "
                  "to judge it)", integer_range=(4, 256), node_only=True),
    ParameterSpec("adapt_threads", 1, "CPU threads of the adaptation worker (it runs at a lower priority than "
                  "inference)", integer_range=(1, 64), node_only=True),
    ParameterSpec("adapt_precision", "auto", "the adaptation worker's training precision: auto = bf16 on CPUs with "
                  "native bf16, else fp32 (independent of precision)",
                  choices=("auto", "fp32", "bf16"), node_only=True),
    ParameterSpec("adapt_batch_size", 2, "crops a step of the adaptation worker, each from its own frame (on a CPU, "
                  "two cost about what one does: measured 2.1x the pixels a second of one, docs/adaptation.md)",
                  integer_range=(1, 16), node_only=True),
    ParameterSpec("adapt_evaluate_every", 50, "adaptation steps between evaluations on the held-back frames (each may "
                  "hand back weights 0.5 % better than the served ones)", integer_range=(1, 100000), node_only=True),
    ParameterSpec("adapt_minutes", 0.0, "adaptation's time budget in minutes from each time adapt is switched on "
                  "(0 = until adapt is set to false); when it is spent the worker ends, its cores go back to inference "
                  "and the served weights stay", float_range=(0.0, 100000.0), node_only=True),
    ParameterSpec("adapt_patience", 20, "held-back evaluations in a row without a 2 % gain on the last one before the "
                  "worker ends as converged (0 = never); weights 0.5 % better than the served ones are still handed "
                  "back", integer_range=(0, 1000), node_only=True),
    ParameterSpec("adapt_switch_period", 60.0, "least seconds between two switches to adapted weights (each switch "
                  "rebuilds, and recompiles, the network)", float_range=(1.0, 86400.0), node_only=True),
)
SPECS = {spec.name: spec for spec in PARAMETERS}
# Changing one of these at run time builds a new predictor (off the callback) and swaps it in.
MODEL_PARAMETERS = ("k", "refinement_levels", "max_disparity", "weights", "precision", "compile")
# Changing one of these at run time stops online adaptation (its file and its weights are per variant).
STOPS_ADAPTATION = ("k", "refinement_levels", "weights", "precision")
NODE_ONLY_PARAMETERS = tuple(spec.name for spec in PARAMETERS if spec.node_only)

# docs/parameters.md holds the table between these markers, rendered by markdown_table().
TABLE_MARKERS = ("<!-- parameter table: rendered from stereonet_ros/pipeline/parameters.py -->",
                 "<!-- /parameter table -->")


def markdown_table() -> str:
    """The reference table of every parameter (default, run-time change, whether the replay reads
    it, meaning with its allowed values), as docs/parameters.md shows it."""
    def shown(value: Any) -> str:
        return ("true" if value else "false") if isinstance(value, bool) else ('""' if value == "" else str(value))

    def allowed(spec: ParameterSpec) -> str:
        if spec.choices:
            return f" [{' / '.join(spec.choices)}]"
        low_high = spec.integer_range or spec.float_range
        return f" [{low_high[0]:g}..{low_high[1]:g}]" if low_high else ""
    rows = ["| parameter | default | at run time | replay and fleet | meaning |", "|---|---|---|---|---|"]
    rows += [f"| `{spec.name}` | `{shown(spec.default)}` | {'yes' if spec.runtime_changeable else 'restart'} | "
             f"{'ignored (node only)' if spec.node_only else 'read'} | {spec.description}{allowed(spec)} |"
             for spec in PARAMETERS]
    return "\n".join(rows)


def update_markdown_table(path: str | os.PathLike) -> None:
    """Rewrite the parameter table between TABLE_MARKERS in ``path`` (docs/parameters.md)."""
    path = pathlib.Path(path)
    text = path.read_text()
    start, end = TABLE_MARKERS
    head, rest = text.split(start, 1)
    path.write_text(f"{head}{start}\n{markdown_table()}\n{end}{rest.split(end, 1)[1]}")


def check_consistency(values: dict[str, Any]) -> None:
    """Rules that involve two parameters."""
    if values["refinement_levels"] > values["k"]:
        raise ValueError(f"refinement_levels={values['refinement_levels']} exceeds k={values['k']} "
                         "(refinement_levels must be in 0..k)")


def load_params_file(path: str | os.PathLike | None, *, node_name: str = "stereonet_node") -> dict[str, Any]:
    """All parameters from a ROS 2 parameter YAML (the node's --params-file), defaults filled in
    for those the file does not set; checked as a whole (see read_params_file). None: the defaults."""
    values = {spec.name: spec.default for spec in PARAMETERS}
    if path is not None:
        values.update(read_params_file(path, node_name=node_name))
    check_consistency(values)
    return values


def read_params_file(path: str | os.PathLike, *, node_name: str = "stereonet_node") -> dict[str, Any]:
    """The parameters a ROS 2 parameter YAML sets, validated, nothing filled in.

    Reads the ``/**`` section and the one for ``node_name`` (either may be namespaced), as
    rcl does; unknown parameters and invalid values raise ValueError naming the file.
    """
    try:
        with open(path, encoding="utf-8") as handle:
            document = yaml.safe_load(handle) or {}
    except (OSError, yaml.YAMLError) as error:
        raise ValueError(f"cannot read parameter file {path}: {error}") from error
    values: dict[str, Any] = {}
    if not isinstance(document, dict):
        raise ValueError(f"{path}: expected a mapping of node names to ros__parameters")
    for key, section in document.items():
        if str(key).rsplit("/", 1)[-1] not in ("**", node_name) or not isinstance(section, dict):
            continue
        for name, value in (section.get("ros__parameters") or {}).items():
            if name not in SPECS:
                raise ValueError(f"{path}: unknown parameter '{name}' (known: {', '.join(SPECS)})")
            try:
                values[name] = SPECS[name].validate(value)
            except ValueError as error:
                raise ValueError(f"{path}: {error}") from error
    return values


def check_model_parameters(values: dict[str, Any]) -> None:
    """The cheap checks of a model change, before anything is built: the variant is consistent
    and the checkpoint exists and holds that variant (its header is read, no network is built).
    Raises ValueError or CheckpointError with the reason."""
    check_consistency(values)
    if values["precision"] == "fp16" and not str(values["device"]).startswith("cuda"):
        raise ValueError("precision 'fp16' needs a CUDA device")
    path = resolve_weights(values["weights"], k=values["k"], refinement_levels=values["refinement_levels"])
    load_checkpoint(path, expected={"k": values["k"], "refinement_levels": values["refinement_levels"]})


def predictor_from_params(params: dict[str, Any]) -> StereoPredictor:
    """The predictor the parameters ask for (node, replay and demo alike): the ``weights`` file,
    or the shipped checkpoint of variant (k, refinement_levels), checked against that variant.
    Raises CheckpointError or ValueError with the reason."""
    return StereoPredictor.from_weights(params["weights"], k=params["k"], refinement_levels=params["refinement_levels"],
                                        max_disparity=params["max_disparity"], device=params["device"],
                                        precision=params["precision"], compile_model=params["compile"])


def default_adapt_output(node_name: str, variant: str, *, environ: dict[str, str] | None = None) -> pathlib.Path:
    """Where a node keeps its adapted weights when ``adapt_output`` is empty:
    $ROS_HOME/stereonet_ros/<full name, '/' as '_'>_<variant>.pt, ROS_HOME defaulting to ~/.ros
    (as ROS 2 places its logs)."""
    environ = os.environ if environ is None else environ
    home = pathlib.Path(environ.get("ROS_HOME") or pathlib.Path.home() / ".ros").expanduser()
    return home / "stereonet_ros" / f"{node_name.strip('/').replace('/', '_')}_{variant}.pt"


def adapt_output_path(values: dict[str, Any], node_name: str) -> pathlib.Path:
    """The file of ``adapt_output`` for these parameters (the default one is per variant)."""
    if values["adapt_output"]:
        return pathlib.Path(values["adapt_output"]).expanduser()
    variant = StereoNetConfig(k=values["k"], refinement_levels=values["refinement_levels"]).variant_name
    return default_adapt_output(node_name, variant)


def unwritable_reason(path: pathlib.Path) -> str:
    """Why a checkpoint cannot be written (atomically) at ``path``, or "" when it can: its folder
    is made if missing, and a file is created and removed there."""
    if path.is_dir():
        return f"{path} is a folder"
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path.parent, prefix=f".{path.name}.", suffix=".probe"):
            pass
    except OSError as error:
        return f"cannot write {path}: {error.strerror or error}"
    if path.exists() and not os.access(path, os.W_OK):
        return f"cannot write {path}: the file is read-only"
    return ""
