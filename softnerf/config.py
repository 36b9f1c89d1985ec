"""Typed configs of the self-model, its renderer and its training, with named presets.

One preset vocabulary for the whole project: `paper` (the paper's numbers, Sec. II, III; for a GPU),
`fast` (a 2-core CPU), `tiny` (tests). Every trick of the training is a switch here, every field is a
command-line option of `softnerf train` (`--train.w-mask 0.2`, `--field.hash-grid.n-levels 12`), and
each config checks its values in `__post_init__`, naming the field.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, get_args, get_type_hints

from softnerf.utils import atomic_write_text

PresetName = Literal["paper", "fast", "precise", "tendon", "tiny"]


def _check(prefix: str, obj: Any, rules: dict[str, tuple[Any, str]]) -> None:
    """Raise a ValueError naming `prefix.field` for the first rule `(predicate, wanted)` that fails;
    Literal-typed fields are checked against their choices."""
    hints = get_type_hints(type(obj))
    for f in dataclasses.fields(obj):
        choices = get_args(hints[f.name]) if getattr(hints[f.name], "__origin__", None) is Literal else ()
        value = getattr(obj, f.name)
        if choices and value not in choices:
            raise ValueError(
                f"{prefix}{f.name}: expected one of {', '.join(map(repr, choices))}, got {value!r}"
            )
    for name, (ok, wanted) in rules.items():
        value = getattr(obj, name)
        if isinstance(value, bool) or not ok(value):
            raise ValueError(f"{prefix}{name}: expected {wanted}, got {value!r}")


def _positive(v: Any) -> bool:
    return isinstance(v, int | float) and v > 0


def _at_least(n: int):
    return lambda v: isinstance(v, int) and v >= n


def _non_negative(v: Any) -> bool:
    return isinstance(v, int | float) and v >= 0


@dataclass
class HashGridConfig:
    n_levels: int = 16
    features_per_level: int = 8
    log2_table_size: int = 19
    base_resolution: int = 32  # R_min = 2^5
    max_resolution: int = 2048  # R_max = 2^11
    init_scale: float = 1e-4
    # "torch" (our HashGrid, CPU and CUDA: on CPU tensors a fused C++ kernel built on first use, the same
    # maths; SOFTNERF_HASH_KERNEL=off, or a failed build, gives pure PyTorch, see model/hash_kernel.py)
    # or "tcnn" (tinycudann's fused grid, CUDA only, opt-in: its parameters are laid out differently, so
    # a tcnn-trained model loads only where tinycudann does)
    backend: Literal["torch", "tcnn"] = "torch"

    def __post_init__(self) -> None:
        _check("field.hash_grid.", self, {
            "n_levels": (_at_least(1), "an integer >= 1"),
            "features_per_level": (_at_least(1), "an integer >= 1"),
            "log2_table_size": (lambda v: isinstance(v, int) and 1 <= v <= 30, "an integer in 1..30"),
            "base_resolution": (_at_least(1), "an integer >= 1"),
            "max_resolution": (lambda v: isinstance(v, int) and v >= self.base_resolution,
                               f"an integer >= base_resolution ({self.base_resolution})"),
            "init_scale": (_positive, "a number > 0"),
        })  # fmt: skip


@dataclass
class FieldConfig:
    """Kinematic-aware SDF hash grid (Sec. II-B, Fig. 2c)."""

    hash_grid: HashGridConfig = dataclasses.field(default_factory=HashGridConfig)
    kinematic_width: int = 128
    kinematic_depth: int = 4
    kinematic_features: int = 32  # dimension of F_k(A)
    sdf_width: int = 128
    sdf_depth: int = 4
    geo_features: int = 15  # dimension of h, the SDF decoder's feature for the colour decoder
    color_width: int = 64
    color_depth: int = 2
    include_xyz: bool = True  # the SDF decoder also sees the (normalised) point itself
    init_radius: float = 0.5  # geometric initialisation: a sphere of this radius in the unit scene box
    init_variance: float = 0.3  # NeuS: s = exp(10 * variance)
    init_fit_steps: int = 150  # regression steps that make the initial field exactly that sphere
    # Cable conditioning. The paper's: F_k concatenated to the grid features (`kinematic_concat`).
    kinematic_concat: bool = True
    # Ours, off in the presets: unbend each point along a learned centre line (a chain of
    # `backbone_segments` constant-curvature arcs whose curvatures an MLP reads from the cables) into a
    # straight canonical trunk before the grid (model.backbone.BackboneWarp); its base pose and length
    # start from the training masks' visual hull
    backbone: bool = False
    # The warp's map from cables to arcs: a free MLP, or the equilibrium of a rod with pull-only cables
    # (model.tendon). Measured and not kept: the MLP as a residual over the rod (it memorises again),
    # and gravity in the rod (docs/results/generalization/README.md)
    backbone_map: Literal["mlp", "tendons"] = "mlp"
    backbone_segments: int = 6
    backbone_width: int = 64
    backbone_depth: int = 3

    def __post_init__(self) -> None:
        if self.backbone_map not in ("mlp", "tendons"):
            raise ValueError(f"field.backbone_map: expected 'mlp' or 'tendons', got {self.backbone_map!r}")
        if not (self.backbone or self.kinematic_concat):
            raise ValueError(
                "field.kinematic_concat: False needs field.backbone: True (the field would not see the "
                "cables at all)"
            )
        _check("field.", self, {
            **{k: (_at_least(1), "an integer >= 1") for k in (
                "kinematic_width", "kinematic_features", "sdf_width", "color_width",
                "backbone_segments", "backbone_width")},
            **{k: (_at_least(2), "an integer >= 2") for k in (
                "kinematic_depth", "sdf_depth", "color_depth", "backbone_depth")},
            "geo_features": (_at_least(0), "an integer >= 0"),
            "init_radius": (_positive, "a number > 0"),
            "init_fit_steps": (_at_least(0), "an integer >= 0"),
        })  # fmt: skip


@dataclass
class TRBSTConfig:
    """The TRBST baseline (Hu, Lin, Lipson). The defaults are our runs so far (docs/paper.md's description
    plus the changes named below); `TRBSTConfig.faithful()` is TRBST as its released code does it
    (github.com/H-Y-H-Y-H/SelfSimRobot: model.py, func.py, train.py, eval/eval.py), each switch's
    faithful value named in its comment."""

    pos_frequencies: int = 10  # model.py PositionalEncoder(n_freqs=10, log_space=True), both inputs
    cmd_frequencies: int = 10
    branch_width: int = 128  # model.py FBV_SM(d_filter=128)
    occupancy_threshold: float = 0.5  # the surface level (until calibrated, see `level_from`)
    # Ours, not docs/paper.md's: with relu, one step that pushes o1 below zero everywhere ends training (every
    # ray renders 0, no gradient reaches any weight; measured on `default`: dead after ~60 iterations).
    # softplus keeps a gradient, and the o1 bias starts at `init_density_bias` so that a ray through the
    # whole box starts near 0.2 rather than ~5 (64 samples without transmittance).
    # Faithful: relu (func.py raw2outputs / OM_rendering: 1 - exp(-relu(o1))) and None (PyTorch's default
    # init of the output layer, model.py); their trainer restarts a run that dies (see methods/trbst.py).
    density_activation: Literal["relu", "softplus"] = "softplus"
    init_density_bias: float | None = -5.0
    # TRBST's silhouette MSE, or the BCE of Eq. 8 that SoftNeRF uses (ours: with the robot on ~1.5% of the
    # pixels, MSE settles on an empty robot; the pixel is clamped to (0, 1) with a pass-through gradient).
    # Faithful: "mse" (train.py: mse_loss(rgb_map, image) on the unclamped pixel sum).
    mask_loss: Literal["mse", "bce"] = "bce"
    # "ours": ReLU after every layer of both branches and a 256 -> 256 -> 128 -> 32 -> 2 decoder;
    # "released" (model.py FBV_SM): each branch Linear -> ReLU -> Linear (no ReLU after the second), the
    # joined 2w features decoded Linear(2w, w) -> ReLU -> Linear(w, w/4) -> Linear(w/4, 2), no ReLU
    # between the last two.
    architecture: Literal["ours", "released"] = "ours"
    # the encoding's frequencies: 2^k pi (ours, NeRF's paper) or 2^k (False: model.py PositionalEncoder)
    encoding_pi: bool = True
    # what the point encoding sees: the point in the normalised scene frame ([-1, 1] over the box; ours)
    # or in metres from the scene's centre ("metres": func.py samples points in metres, the arm's
    # workspace centred on the origin)
    pos_input: Literal["normalized", "metres"] = "normalized"
    # the normalised commands ([-1, 1] over each cable's range) are multiplied by this before the
    # encoding. Faithful: pi / 2, the span of their motor angles (+-90 deg, in radians: func.py
    # model_forward, arm_angle / 180 * pi)
    cmd_scale: float = 1.0
    # the per-sample value the pixel sums, alpha * v(o0): v = sigmoid (ours) or "none", o0 itself
    # (func.py raw2outputs / OM_rendering: alpha * raw[..., 0])
    value_activation: Literal["sigmoid", "none"] = "sigmoid"
    # where the Q samples of a ray lie: section midpoints of [near, far], jittered per ray in training
    # (ours), or "released" (func.py sample_stratified): Q points from near to far with both ends, each
    # moved inside its bin by one random offset shared by all rays of the batch, in training and in
    # inference alike (their model_forward always perturbs)
    sampling: Literal["midpoints", "released"] = "midpoints"
    # the value whose level set is the shape: the opacity alpha (ours), or "contribution", the sample's
    # term of the pixel sum alpha * v(o0) (eval/eval.py: the points with alpha * o0 > 0.1)
    shape_value: Literal["alpha", "contribution"] = "alpha"
    # how the surface level is chosen: "meshes" (ours: the best inside-IoU on labelled points of the
    # training configurations' 3D meshes, information TRBST never had), "masks" (from its own training
    # signal: the level whose silhouettes best match the training masks, `trbst.calibrate_level_on_masks`)
    # or "fixed" (`occupancy_threshold` as given; eval/eval.py takes 0.1)
    level_from: Literal["meshes", "masks", "fixed"] = "meshes"
    # the part of their restart rule a new model can take by itself (train.py restarts, with fresh
    # weights, a run whose validation loss stalls, as a dead relu field's does): draw the initial weights
    # again, up to 1000 times (their n_restarts), while o1 <= 0 on a grid over the whole scene for every
    # probed command (relu: no gradient anywhere). Faithful: True; a death later in training needs the
    # trainer's restart.
    redraw_dead_init: bool = False

    def __post_init__(self) -> None:
        _check("trbst.", self, {
            "pos_frequencies": (_at_least(0), "an integer >= 0"),
            "cmd_frequencies": (_at_least(0), "an integer >= 0"),
            "branch_width": (_at_least(1), "an integer >= 1"),
            "occupancy_threshold": (lambda v: isinstance(v, int | float) and 0 < v < 1, "a number in (0, 1)"),
            "cmd_scale": (_positive, "a number > 0"),
        })  # fmt: skip
        for name in ("encoding_pi", "redraw_dead_init"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"trbst.{name}: expected a bool, got {getattr(self, name)!r}")
        bias = self.init_density_bias
        if bias is not None and (isinstance(bias, bool) or not isinstance(bias, int | float)):
            raise ValueError(f"trbst.init_density_bias: expected None or a number, got {bias!r}")

    @classmethod
    def faithful(cls, **changes: Any) -> TRBSTConfig:
        """TRBST as its released code does it (the switches above at their faithful values), with
        `changes` on top (e.g. smaller widths for a test). The surface level comes from the training
        masks; 0.1 (eval/eval.py's level) stands until it is calibrated."""
        import math

        released: dict[str, Any] = dict(
            density_activation="relu", init_density_bias=None, mask_loss="mse", architecture="released",
            encoding_pi=False, pos_input="metres", cmd_scale=math.pi / 2, value_activation="none",
            sampling="released", shape_value="contribution", level_from="masks", occupancy_threshold=0.1,
            redraw_dead_init=True,
        )  # fmt: skip
        return cls(**{**released, **changes})


@dataclass
class RenderConfig:
    n_uniform: int = 64  # Q uniform samples per ray
    n_importance: int = 64  # Q importance samples (NeuS hierarchical up-sampling)
    up_sample_steps: int = 4  # fixed-sharpness steps, inv_s = 64 * 2^i as in NeuS
    n_uniform_render: int | None = None  # uniform samples kept in the rendered set (None = all, NeuS)
    perturb: bool = True
    box_margin: float = 0.05  # fraction of the scene box added on each side for near/far

    def __post_init__(self) -> None:
        _check("render.", self, {
            "n_uniform": (_at_least(2), "an integer >= 2"),
            "n_importance": (_at_least(0), "an integer >= 0"),
            "up_sample_steps": (_at_least(0), "an integer >= 0"),
            "box_margin": (_non_negative, "a number >= 0"),
        })  # fmt: skip
        keep = self.n_uniform_render
        if keep is not None and not (isinstance(keep, int) and 2 <= keep <= self.n_uniform):
            raise ValueError(
                f"render.n_uniform_render: expected None or an integer in 2..n_uniform, got {keep!r}"
            )


@dataclass
class TrainConfig:
    iters: int = 100_000
    lr: float = 1e-2  # hash grid
    lr_mlp: float = 1e-3
    lr_variance: float | None = None  # of the NeuS sharpness parameter (None: lr_mlp, as NeuS)
    lr_backbone: float | None = None  # of field.backbone's MLP, base pose and rest lengths (None: lr_mlp)
    warmup_iters: int = 500
    # after the warm-up: "cosine" decay to lr * lr_final_ratio; "plateau" (TRBST's released trainer) keeps
    # the rates and multiplies them by plateau_factor each time the validation loss (mask MSE on every
    # pixel of validation_images training images at validation_resolution, every validate_every
    # iterations) has not improved for more than plateau_patience validations (the defaults: 50
    # validations 100 steps apart, as in c965532's train.py; the faithful TRBST row uses its later 20 x 1000)
    lr_schedule: Literal["cosine", "plateau"] = "cosine"
    lr_final_ratio: float = 0.05
    plateau_factor: float = 0.1
    plateau_patience: int = 50
    validate_every: int = 100
    validation_images: int = 4
    validation_resolution: int = 100  # pixels along the image's long side
    # stop the run once that validation loss has not set a new best for more than this many validations
    # in a row (0: never; TRBST's released trainer: 100, `train.trainer.EarlyStop`)
    early_stop_patience: int = 0
    rays_per_image: int = 256  # 64 error-guided + 192 uniform (Sec. II-C)
    images_per_iter: int = 1  # the paper: one image's rays per iteration
    w_color: float = 1.0  # Eq. 9
    w_eikonal: float = 0.1
    w_mask: float = 0.1
    color_loss_in_mask_only: bool = False  # real data: the background is not part of the model
    cos_anneal_iters: int = 5000  # NeuS cos-annealing from 0 to 1
    # progressive hash levels (coarse to fine, as in Neuralangelo)
    progressive_levels: bool = True
    start_levels: int = 4
    level_every: int = 2000
    # error-guided adaptive sampling (Sec. II-C)
    error_guide: bool = True
    coarse_iters: int = 10_000  # mask-supervised coarse phase before the error maps exist
    n_error_rays: int = 64  # per image, drawn from the error-map PDF
    error_downsample: int = 20  # N
    error_refresh_every: int = 1000  # iterations between refreshes of a share of the error maps
    error_refresh_images: int = 0  # images refreshed each time, 0 = all
    error_floor: float = 1e-3  # added to the error map so the PDF covers every pixel
    # ours, 0 in the paper's preset: rays per image drawn uniformly inside the silhouette's box (grown
    # by box_margin times its size); the rest of the uniform rays still cover the whole frame
    box_rays: int = 0
    box_margin: float = 0.1
    # TRBST's released trainer (train.py): uniform rays from the image's centre half in the first
    # iterations (0: never), and Adam's second-moment decay (ours 0.99, PyTorch's and theirs 0.999)
    center_crop_iters: int = 0
    adam_beta2: float = 0.99
    # TRBST's released rule: a field that has died (no gradient reaches any weight) starts again from
    # fresh weights and a fresh optimiser state, checked at every log row (the iteration count goes on)
    restart_dead: bool = False
    # bookkeeping
    log_every: int = 50
    checkpoint_every: int = 2000
    seed: int = 0
    threads: int = 0  # 0 = the idle cores: those not kept busy by other processes (utils.idle_cores)

    def __post_init__(self) -> None:
        _check("train.", self, {
            **{k: (_at_least(1), "an integer >= 1") for k in (
                "iters", "rays_per_image", "images_per_iter", "error_downsample", "error_refresh_every",
                "validate_every", "validation_images",
                "log_every", "checkpoint_every", "level_every", "start_levels")},
            **{k: (_at_least(0), "an integer >= 0") for k in (
                "warmup_iters", "cos_anneal_iters", "coarse_iters", "error_refresh_images", "seed",
                "threads", "plateau_patience", "early_stop_patience")},
            **{k: (_positive, "a number > 0") for k in ("lr", "lr_mlp")},
            **{k: (_non_negative, "a number >= 0") for k in (
                "w_color", "w_eikonal", "w_mask", "error_floor")},
            "lr_final_ratio": (lambda v: isinstance(v, int | float) and 0 <= v <= 1, "a number in [0, 1]"),
            "n_error_rays": (lambda v: isinstance(v, int) and 0 <= v <= self.rays_per_image,
                             f"an integer in 0..rays_per_image ({self.rays_per_image})"),
            "box_rays": (lambda v: isinstance(v, int) and 0 <= v <= self.rays_per_image - self.n_error_rays,
                         f"an integer in 0..rays_per_image - n_error_rays "
                         f"({self.rays_per_image - self.n_error_rays})"),
            "box_margin": (_non_negative, "a number >= 0"),
            "center_crop_iters": (_at_least(0), "an integer >= 0"),
            "plateau_factor": (lambda v: isinstance(v, int | float) and 0 < v < 1, "a number in (0, 1)"),
            "validation_resolution": (_at_least(8), "an integer >= 8"),
            "adam_beta2": (lambda v: isinstance(v, int | float) and 0 <= v < 1, "a number in [0, 1)"),
        })  # fmt: skip
        for name in ("lr_variance", "lr_backbone"):
            value = getattr(self, name)
            if value is not None and not _positive(value):
                raise ValueError(f"train.{name}: expected None or a number > 0, got {value!r}")


@dataclass
class Config:
    method: Literal["softnerf", "trbst"] = "softnerf"  # the method class (softnerf.model.methods)
    preset: PresetName = "paper"  # the preset this config started from
    field: FieldConfig = dataclasses.field(default_factory=FieldConfig)
    trbst: TRBSTConfig = dataclasses.field(default_factory=TRBSTConfig)
    render: RenderConfig = dataclasses.field(default_factory=RenderConfig)
    train: TrainConfig = dataclasses.field(default_factory=TrainConfig)

    def __post_init__(self) -> None:
        _check("", self, {})

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def check_trains_as_set(self) -> None:
        """Refuse a training that would ignore options: method trbst with SoftNeRF's field options
        changed from its preset's (TRBST has its own field, `trbst.*`). Not checked when a saved model
        is loaded, so older runs stay readable."""
        if self.method == "trbst" and self.preset in PRESETS:
            preset_field = dataclasses.asdict(PRESETS[self.preset]().field)
            changed = [
                name for name, _, _ in config_diff(preset_field, dataclasses.asdict(self.field), "field.")
            ]
            if changed:
                raise ValueError(
                    f"{', '.join(changed)}: SoftNeRF's field options; method trbst has its own field "
                    "(trbst.*) and would ignore them"
                )

    @classmethod
    def from_dict(cls, data: dict[str, Any], source: str = "config") -> Config:
        return _from_dict(cls, data, source)

    def save(self, path: Path) -> None:
        atomic_write_text(Path(path), json.dumps(self.to_dict(), indent=2))

    @classmethod
    def load(cls, path: Path) -> Config:
        path = Path(path)
        try:
            data = json.loads(path.read_text())
        except FileNotFoundError:
            raise
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path}: not valid JSON ({exc})") from exc
        return cls.from_dict(data, source=str(path))


# Options that were measured, did not pay and were deleted (their history: git and docs/results/
# precision/README.md): (class, field) -> the value that meant "off". A saved config that holds one at that
# value still loads (the field is dropped); one that used it cannot be rebuilt by this version.
REMOVED: dict[tuple[str, str], Any] = {
    ("FieldConfig", "kinematic_init"): "torch",
    ("FieldConfig", "deformation"): False,
    ("FieldConfig", "deform_width"): None,
    ("FieldConfig", "deform_depth"): None,
    ("FieldConfig", "deform_frequencies"): None,
    ("TrainConfig", "mask_loss_pass_through"): False,
    ("TrainConfig", "w_mask_sdf"): 0.0,
    ("TrainConfig", "eikonal"): "analytic",
    ("TrainConfig", "fd_eps"): None,
    ("TrainConfig", "error_map"): "image",
    ("TrainConfig", "error_box_blocks"): None,
    ("TrainConfig", "config_error_share"): 0.0,
    ("TrainConfig", "config_error_rate"): None,
    ("TrainConfig", "cable_jitter"): 0.0,
    ("FieldConfig", "backbone_gravity"): False,
}  # None: a parameter of a removed option, any value loads


def _from_dict(cls: type, data: dict[str, Any], source: str) -> Any:
    if not isinstance(data, dict):
        raise ValueError(f"{source}: expected an object for {cls.__name__}")
    kwargs = {}
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for key, value in data.items():
        if (cls.__name__, key) in REMOVED and key not in fields:
            off = REMOVED[(cls.__name__, key)]
            if off is None or value == off:
                continue
            raise ValueError(
                f"{source}: {key} = {value!r}: this option was removed (measured no gain, docs/results/); "
                "a run that used it needs the version that made it"
            )
        if key not in fields:
            raise ValueError(f"{source}: unknown field {key!r} in {cls.__name__}")
        default = (
            fields[key].default_factory() if fields[key].default_factory is not dataclasses.MISSING else None
        )
        if dataclasses.is_dataclass(default):
            kwargs[key] = _from_dict(type(default), value, source)
        else:
            kwargs[key] = value
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{source}: {exc}") from exc


def config_diff(a: dict[str, Any], b: dict[str, Any], prefix: str = "") -> list[tuple[str, Any, Any]]:
    """(dotted name, value in a, value in b) of every leaf of the nested dicts `a` (its keys) where `b`
    differs, in a's order (`Config.to_dict` values)."""
    out = []
    for k, x in a.items():
        y = b.get(k)
        if isinstance(x, dict) and isinstance(y, dict):
            out += config_diff(x, y, f"{prefix}{k}.")
        elif x != y:
            out.append((f"{prefix}{k}", x, y))
    return out


def paper() -> Config:
    """The paper's numbers: 16 levels 2^5..2^11, 8 features, 4x128 MLPs, 64+64 samples, 256 rays of one
    image per iteration (64 error-guided + 192 uniform), 10k coarse iterations, 100k iterations."""
    return Config(preset="paper")


def fast() -> Config:
    """Trains in about half an hour on a 2-core CPU (see docs/results)."""
    cfg = Config(preset="fast")
    cfg.field.hash_grid = HashGridConfig(
        n_levels=8, features_per_level=4, log2_table_size=16, base_resolution=16, max_resolution=256
    )
    cfg.field.kinematic_width = 64
    cfg.field.sdf_width = 64
    cfg.field.sdf_depth = 3
    # a dense SDF-only search (64) but a short differentiable pass: 16 uniform + 32 importance samples
    cfg.render = RenderConfig(n_uniform=64, n_importance=32, up_sample_steps=2, n_uniform_render=16)
    cfg.train = TrainConfig(
        iters=3000,
        lr=1e-2,
        lr_mlp=1e-3,
        warmup_iters=100,
        rays_per_image=64,
        images_per_iter=8,
        n_error_rays=32,  # the robot covers ~1.5% of a 200 px image: half the rays from the error PDF
        box_rays=24,  # and most of the rest inside the silhouette's box (8 over the whole frame)
        lr_variance=1e-2,  # a sharper surface sooner: the tip is a few pixels wide
        coarse_iters=100,
        error_refresh_every=200,
        error_refresh_images=256,
        start_levels=2,
        level_every=250,
        cos_anneal_iters=1000,
        log_every=25,
        checkpoint_every=500,
    )
    return cfg


def precise() -> Config:
    """`fast` with each point unbent along a cable-driven centre line before the hash grid
    (`field.backbone`, beyond the paper) and that warp at three times the MLPs' learning rate: the tip
    and the bends of cable settings it was not trained on come out right far more often, at 1.7-2.4x
    the time per step (docs/results/precision/README.md, on both test robots)."""
    cfg = fast()
    cfg.preset = "precise"
    cfg.field.backbone = True
    cfg.train.lr_backbone = 3e-3
    return cfg


def tendon() -> Config:
    """`precise` with the warp's arcs from the mechanics of a rod with pull-only cables
    (`field.backbone_map tendons`, model.tendon; its levers first fitted to the training masks' visual
    hulls) instead of a free MLP: a handful of numbers per arc and per cable from cables to shape,
    which carries to cable settings far from the training ones. The field still sees F_k beside the
    unbent point, for the details the rod does not bend (chosen on validation settings:
    docs/results/generalization/README.md)."""
    cfg = precise()
    cfg.preset = "tendon"
    cfg.field.backbone_map = "tendons"
    return cfg


def tiny() -> Config:
    """Seconds on a CPU: for tests."""
    cfg = Config(preset="tiny")
    cfg.field.hash_grid = HashGridConfig(
        n_levels=4, features_per_level=2, log2_table_size=12, base_resolution=8, max_resolution=64
    )
    cfg.field.kinematic_width = 32
    cfg.field.kinematic_depth = 2
    cfg.field.kinematic_features = 8
    cfg.field.sdf_width = 32
    cfg.field.sdf_depth = 2
    cfg.field.geo_features = 7
    cfg.field.color_width = 16
    cfg.field.init_fit_steps = 40
    cfg.trbst = TRBSTConfig(pos_frequencies=4, cmd_frequencies=2, branch_width=32)
    cfg.render = RenderConfig(n_uniform=48, n_importance=16, up_sample_steps=2, n_uniform_render=8)
    cfg.train = TrainConfig(
        iters=400,
        lr=1e-2,
        lr_mlp=1e-3,
        warmup_iters=10,
        rays_per_image=64,
        images_per_iter=2,
        n_error_rays=32,
        coarse_iters=50,
        error_downsample=8,
        error_refresh_every=50,
        start_levels=2,
        level_every=50,
        cos_anneal_iters=100,
        log_every=10,
        checkpoint_every=100,
    )
    return cfg


PRESETS = {"paper": paper, "fast": fast, "precise": precise, "tendon": tendon, "tiny": tiny}

# the parts of the training schedule given in iterations, which `scale_schedule` scales with the total
SCALED_SCHEDULE = ("warmup_iters", "coarse_iters", "cos_anneal_iters", "level_every", "error_refresh_every")


def scale_schedule(cfg: Config, iters: int) -> Config:
    """A copy of `cfg` trained for `iters` iterations with its schedule (warm-up, coarse phase,
    cos-annealing, level activation, error-map refreshes) scaled by iters / cfg.train.iters."""
    if not isinstance(iters, int) or iters < 1:
        raise ValueError(f"iters: expected an integer >= 1, got {iters!r}")
    out = Config.from_dict(cfg.to_dict())
    factor = iters / cfg.train.iters
    out.train.iters = iters
    if factor != 1.0:
        for name in SCALED_SCHEDULE:
            setattr(out.train, name, max(1, round(getattr(cfg.train, name) * factor)))
    return out


def preset(name: str) -> Config:
    """A fresh config of the named preset."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}")
    return PRESETS[name]()
