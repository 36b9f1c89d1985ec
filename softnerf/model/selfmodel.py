"""`SelfModel`: the plug-in. Everything other code needs from a trained self-model.

model = SelfModel.load("runs/trunk")
d = model.sdf(points, cable_lengths)        # (P,) or (B, P), metres, numpy or torch as given
mesh = model.mesh(cable_lengths)            # trimesh.Trimesh in metres
mesh = model.mesh(cable_lengths, colors=True)  # ... with vertex colours from the colour decoder
out = model.render(camera, cable_lengths)   # {"rgb": (H, W, 3), "mask": (H, W), "depth": (H, W)}
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from softnerf.config import Config
from softnerf.data.labelled import LabelledPoints
from softnerf.model.encoders import check_grid_device
from softnerf.model.methods import SelfModelNet, make_network
from softnerf.render.mesh import extract_mesh
from softnerf.render.rays import pixel_rays
from softnerf.utils import atomic_write, flush_denormals, resolve_device

FORMAT = "softnerf-model/1"


class SelfModel:
    """A trained SoftNeRF (or TRBST) self-model of a cable-driven robot.

    `mesh(cable_lengths, resolution=256, bounds=None, colors=False)`: the predicted surface as a
    trimesh.Trimesh in metres. With `colors=True` each vertex gets an RGBA colour (uint8) from the
    method's colour decoder, evaluated at the vertex with the view direction along the negative vertex
    normal: the colour seen looking at the surface head-on (the decoder is view-dependent; head-on is
    the one direction every vertex has, and the one a camera facing that part of the body sees). Only
    a method with a colour decoder has colours (`has_colors`: SoftNeRF yes; TRBST, which renders a
    silhouette only, no: `colors=True` raises ValueError for it).
    """

    def __init__(self, net: SelfModelNet, cable_names: list[str] | None = None, meta: dict | None = None):
        self.net = net.eval()
        self.cable_names = list(cable_names or [f"cable{i}" for i in range(net.num_cables)])
        self.meta = dict(meta or {})

    # -- construction and files -------------------------------------------------------------------
    @classmethod
    def create(
        cls,
        config: Config,
        scene_box: np.ndarray,
        cable_length_range: np.ndarray,
        cable_names: list[str] | None = None,
        device: str | torch.device = "auto",
    ) -> SelfModel:
        dev = resolve_device(device)
        net = make_network(config, scene_box, cable_length_range)
        check_grid_device(net, dev)
        net = net.to(dev)
        net.initialize()
        return cls(net, cable_names)

    def checkpoint(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "config": self.config.to_dict(),
            "scene_box": self.scene_box.tolist(),
            "cable_length_range": self.cable_length_range.tolist(),
            "cable_names": self.cable_names,
            "meta": self.meta,
            "state_dict": {k: v.detach().cpu() for k, v in self.net.state_dict().items()},
        }

    def copy(self, device: str | torch.device | None = None) -> SelfModel:
        """An independent copy of the model (weights, config, metadata), on `device` (default: its own)."""
        return SelfModel.from_checkpoint(self.checkpoint(), self.device if device is None else device, "copy")

    def save(self, path: str | Path) -> None:
        """Write the model to a .pt file atomically."""
        atomic_write(Path(path), lambda tmp: torch.save(self.checkpoint(), tmp))

    @classmethod
    def from_checkpoint(
        cls, ckpt: dict[str, Any], device: str | torch.device = "auto", source: str = ""
    ) -> SelfModel:
        for key in ("format", "config", "scene_box", "cable_length_range", "state_dict"):
            if key not in ckpt:
                raise ValueError(f"{source}: not a SoftNeRF model (field {key!r} missing)")
        if ckpt["format"] != FORMAT:
            raise ValueError(f"{source}: field 'format' is {ckpt['format']!r}, expected {FORMAT!r}")
        config = Config.from_dict(ckpt["config"], source=f"{source}:config")
        dev = resolve_device(device)
        try:  # e.g. a tcnn grid where tinycudann or CUDA is missing, or asked onto the CPU
            net = make_network(config, np.asarray(ckpt["scene_box"]), np.asarray(ckpt["cable_length_range"]))
            check_grid_device(net, dev)
        except ValueError as exc:
            raise ValueError(f"{source}: {exc}") from exc
        try:
            net.load_state_dict(ckpt["state_dict"])
        except (RuntimeError, TypeError, AttributeError) as exc:  # weights of another config or version
            first = str(exc).strip().splitlines()
            detail = " ".join(line.strip() for line in first[1:3]) or (first[0] if first else "")
            raise ValueError(
                f"{source}: field 'state_dict' does not match the model its config describes ({detail})"
            ) from None
        return cls(net.to(dev), ckpt.get("cable_names"), ckpt.get("meta"))

    @classmethod
    def load(cls, path: str | Path, device: str | torch.device = "auto") -> SelfModel:
        """Load from a run folder (its `model.pt`, else its last checkpoint) or a .pt file."""
        path = Path(path)
        if path.is_dir():
            candidates = [path / "model.pt", path / "checkpoints" / "last.pt"]
            found = next((c for c in candidates if c.exists()), None)
            if found is None:
                raise FileNotFoundError(f"{path}: no model.pt or checkpoints/last.pt in this run folder")
            path = found
        if not path.exists():
            raise FileNotFoundError(f"{path}: no such model file")
        try:
            ckpt = torch.load(path, map_location="cpu", weights_only=True)  # a file must not run code
        except Exception as exc:  # a truncated or foreign file
            raise ValueError(f"{path}: cannot be read as a SoftNeRF model ({exc})") from exc
        if not isinstance(ckpt, dict):
            raise ValueError(f"{path}: not a SoftNeRF model (a {type(ckpt).__name__}, not a checkpoint dict)")
        if "model" in ckpt and "format" not in ckpt:  # a training checkpoint
            ckpt = ckpt["model"]
        return cls.from_checkpoint(ckpt, device, source=str(path))

    # -- properties ------------------------------------------------------------------------------
    @property
    def device(self) -> torch.device:
        return next(self.net.parameters()).device

    @property
    def config(self) -> Config:
        """The model's config (its method's surface level included, once calibrated)."""
        return self.net.cfg

    @property
    def method(self) -> str:
        return self.net.name

    @property
    def num_cables(self) -> int:
        return self.net.num_cables

    @property
    def cable_length_range(self) -> np.ndarray:
        return self.net.norm.cable_length_range.detach().cpu().numpy().astype(np.float64)

    @property
    def scene_box(self) -> np.ndarray:
        return self.net.norm.scene_box.detach().cpu().numpy().astype(np.float64)

    # -- queries ---------------------------------------------------------------------------------
    def _cables(self, cable_lengths: Any) -> tuple[torch.Tensor, bool]:
        c = torch.as_tensor(cable_lengths, dtype=torch.float32, device=self.device)
        single = c.ndim == 1
        c = c[None] if single else c
        if c.ndim != 2 or c.shape[1] != self.num_cables:
            raise ValueError(
                f"cable_lengths: expected ({self.num_cables},) or (B, {self.num_cables}), got {tuple(c.shape)}"  # noqa: E501
            )
        if not bool(torch.isfinite(c).all()):
            raise ValueError("cable_lengths: contains NaN or inf")
        return c, single

    def sdf(self, points: Any, cable_lengths: Any, chunk: int = 2**18) -> Any:
        """Signed distance (metres, negative inside) at `points` (P, 3) for cable lengths (C,) -> (P,)
        or (B, C) -> (B, P). Numpy in, numpy out; torch in, torch out (differentiable when the inputs
        require grad, e.g. for gradient-based planning). For TRBST: threshold - occupancy."""
        as_numpy = not isinstance(points, torch.Tensor) and not isinstance(cable_lengths, torch.Tensor)
        p = torch.as_tensor(points, dtype=torch.float32, device=self.device)
        if p.ndim != 2 or p.shape[1] != 3:
            raise ValueError(f"points: expected (P, 3), got {tuple(p.shape)}")
        c, single = self._cables(cable_lengths)
        needs_grad = torch.is_grad_enabled() and (p.requires_grad or c.requires_grad)
        with torch.set_grad_enabled(needs_grad), flush_denormals():
            f_k = self.net.kinematic_features(c)
            P = p.shape[0]
            rows = []
            per_chunk = max(1, chunk // max(P, 1))
            for b0 in range(0, c.shape[0], per_chunk):
                fk = f_k[b0 : b0 + per_chunk]
                if P <= chunk:
                    rows.append(self.net.sdf(p, fk))
                else:
                    rows.append(
                        torch.cat([self.net.sdf(p[i : i + chunk], fk) for i in range(0, P, chunk)], dim=1)
                    )
            out = torch.cat(rows, dim=0)
        out = out[0] if single else out
        return out.detach().cpu().numpy() if as_numpy else out

    @property
    def has_colors(self) -> bool:
        """Whether the method has a colour decoder (`mesh(..., colors=True)`): SoftNeRF yes, TRBST no."""
        return self.net.has_colors

    def mesh(
        self,
        cable_lengths: Any,
        resolution: int = 256,
        bounds: np.ndarray | None = None,
        colors: bool = False,
    ):
        """The predicted surface for one set of cable lengths: marching cubes on the zero level set
        (TRBST: on its occupancy threshold), in metres. An empty mesh if the model predicts nothing.
        `colors`: vertex colours from the colour decoder, seen head-on (see the class docstring)."""
        c, single = self._cables(cable_lengths)
        if not single and c.shape[0] != 1:
            raise ValueError("mesh: one set of cable lengths at a time")
        if colors and not self.has_colors:
            raise ValueError(
                f"colors: the {self.method} model has no colour decoder (it renders a silhouette only)"
            )
        with torch.no_grad(), flush_denormals():
            f_k = self.net.kinematic_features(c)

            def sdf_fn(x: torch.Tensor) -> torch.Tensor:
                return self.net.sdf(x.to(self.device, torch.float32), f_k)[0]

            surface = extract_mesh(
                sdf_fn,
                self.scene_box if bounds is None else bounds,
                resolution=resolution,
                device=self.device,
            )
            if colors and len(surface.vertices):
                surface.visual.vertex_colors = self._vertex_colors(surface, f_k)
            return surface

    def _vertex_colors(self, surface: Any, f_k: torch.Tensor, chunk: int = 2**16) -> np.ndarray:
        """(V, 4) uint8 RGBA: the colour decoder at each vertex of `surface` (metres), looking along the
        negative vertex normal (marching cubes' normals point outward), for kinematic features f_k
        (1, K). Call under no_grad."""
        dev = self.device
        verts = torch.from_numpy(np.array(surface.vertices, dtype=np.float32)).to(dev)
        normals = torch.from_numpy(np.array(surface.vertex_normals, dtype=np.float32)).to(dev)
        dirs = -torch.nn.functional.normalize(normals, dim=-1)
        rgb = []
        for i in range(0, verts.shape[0], chunk):
            x = self.net.norm.points(verts[i : i + chunk])  # the field's normalised frame
            rgb.append(self.net.color_at(x, dirs[i : i + chunk], f_k.expand(x.shape[0], -1)))
        rgb8 = (torch.cat(rgb).clamp(0.0, 1.0) * 255.0).round().to(torch.uint8).cpu().numpy()
        return np.concatenate([rgb8, np.full((len(rgb8), 1), 255, dtype=np.uint8)], axis=1)

    @property
    def calibrates_surface(self) -> bool:
        """Whether the method's surface level is chosen on data (`calibrate_surface`), not fixed."""
        return self.net.calibrates_surface

    def calibrate_surface(self, samples: LabelledPoints) -> dict[str, Any] | None:
        """Choose the surface level of a method whose level is not fixed by construction (TRBST) on
        labelled points (`softnerf.data.labelled`), and keep it. Returns {"level", "iou", "configs"},
        or None (and nothing changed) for a method with a fixed level (SoftNeRF: SDF = 0)."""
        if not self.calibrates_surface:
            return None
        values = self.net.calibration_values(samples, self.sdf)
        found = self.net.calibrate_surface(values, samples.inside)
        return None if found is None else {**found, "configs": samples.configs}

    def calibrate_on_training_masks(self, dataset: Any) -> dict[str, Any] | None:
        """Choose the surface level of a method that takes it from its own training signal (TRBST with
        `level_from="masks"`) on the training split's masks, and keep it: {"level", "iou", "frames"}.
        None (nothing changed) for the other methods. No 3D mesh is read."""
        return self.net.calibrate_on_training_masks(self, dataset)

    def render(
        self, camera: Any, cable_lengths: Any, chunk: int = 8192, with_rgb: bool = True
    ) -> dict[str, np.ndarray]:
        """Render a camera (`softnerf.data.Camera`: c2w OpenGL, fx, fy, cx, cy, width, height) for one
        set of cable lengths -> {"rgb": (H, W, 3), "mask": (H, W), "depth": (H, W)} in [0, 1] / metres."""
        c, _ = self._cables(cable_lengths)
        H, W = int(camera.height), int(camera.width)
        rows, cols = torch.meshgrid(torch.arange(H), torch.arange(W), indexing="ij")
        pixels = torch.stack([cols.reshape(-1), rows.reshape(-1)], dim=-1).to(self.device)
        out = self.render_pixels(camera, c[0], pixels, chunk=chunk, with_rgb=with_rgb)
        return {k: v.reshape(H, W, -1).squeeze(-1).cpu().numpy() for k, v in out.items()}

    def render_pixels(
        self,
        camera: Any,
        cable_lengths: torch.Tensor,
        pixels: torch.Tensor,
        chunk: int = 8192,
        with_rgb: bool = True,
        bound: bool | None = None,
    ) -> dict[str, torch.Tensor]:
        """Render the given pixels (N, 2) = (column, row), possibly fractional, without gradients:
        {"rgb" (when `with_rgb`), "mask", "depth"}. `bound`: first bound the surface for these cables
        on a coarse grid (`SelfModelNet.surface_bound`) so that rays missing it cost nothing; default:
        for 4096 pixels or more, where it pays for its grid."""
        dev = self.device
        c2w = torch.tensor(np.array(camera.c2w), dtype=torch.float32, device=dev)
        K = torch.tensor([camera.fx, camera.fy, camera.cx, camera.cy], dtype=torch.float32, device=dev)
        n = pixels.shape[0]
        keys = ("rgb", "mask", "depth") if with_rgb else ("mask", "depth")
        outs: dict[str, list[torch.Tensor]] = {k: [] for k in keys}
        with torch.no_grad(), flush_denormals():
            f_k = self.net.kinematic_features(
                torch.as_tensor(cable_lengths, device=dev).float().reshape(1, -1)
            )
            box = self.net.surface_bound(f_k) if (n >= 4096 if bound is None else bound) else None
            for i in range(0, n, chunk):
                px = pixels[i : i + chunk].to(dev)
                o, d = pixel_rays(c2w.expand(px.shape[0], 4, 4), K.expand(px.shape[0], 4), px)
                out = self.net.render_inference(o, d, f_k, with_rgb=with_rgb, box=box)
                for k in keys:
                    outs[k].append(out[k])
        return {k: torch.cat(v, dim=0) for k, v in outs.items()}
