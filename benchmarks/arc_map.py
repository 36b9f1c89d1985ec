"""Is the backbone's cables -> arcs map the limit between training settings?
(docs/results/precision/README.md)

    .venv/bin/python benchmarks/arc_map.py RUN/model.pt DATA [--degrees 0 1 2 3] [--json FILE]

A `field.backbone` model maps the cable lengths to each arc's curvature and stretch with a small MLP.
This replaces that MLP by a polynomial of degree d in the normalised cable lengths, fitted by least
squares to the MLP's own outputs on the training settings, and scores the held-out settings again
(meshes at 256^3, `softnerf.eval.evaluate`). Degree 0 is the model itself. If a smoother map fitted to
the same training settings scored better between them, the MLP would be overfitting; the residual says
how far from a polynomial of that degree the learned map is.
"""

from __future__ import annotations

import argparse
import itertools
from pathlib import Path

import numpy as np
import torch
from torch import nn

from softnerf.data import load_dataset
from softnerf.eval.evaluate import evaluate
from softnerf.eval.report import machine_info
from softnerf.model import SelfModel
from softnerf.utils import write_json


def monomials(x: torch.Tensor, degree: int) -> torch.Tensor:
    """(B, C) -> (B, M): every monomial of the C inputs up to `degree`, the constant included."""
    cols = [torch.ones(len(x), 1, dtype=x.dtype)]
    for d in range(1, degree + 1):
        for idx in itertools.combinations_with_replacement(range(x.shape[1]), d):
            cols.append(x[:, list(idx)].prod(dim=1, keepdim=True))
    return torch.cat(cols, dim=1)


class PolynomialMap(nn.Module):
    def __init__(self, weights: torch.Tensor, degree: int):
        super().__init__()
        self.weights, self.degree = weights, degree

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return monomials(x, self.degree) @ self.weights


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("model", type=Path)
    parser.add_argument("data", type=Path)
    parser.add_argument("--degrees", type=int, nargs="+", default=[0, 1, 2, 3])
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    torch.set_num_threads(1)
    dataset = load_dataset(args.data)
    cables = torch.tensor(np.stack([np.asarray(v) for v in dataset.configs("train").values()]),
                          dtype=torch.float32)  # fmt: skip
    rows = {}
    for degree in args.degrees:
        model = SelfModel.load(args.model)  # afresh: a degree replaces the model's MLP
        backbone = getattr(model.net.field, "backbone", None)
        if backbone is None:
            parser.error(f"{args.model}: not a backbone model (field.backbone is off)")
        x = model.net.norm.cables(cables)
        residual = 0.0
        if degree > 0:
            with torch.no_grad():
                y = backbone.mlp(x).double()
                features = monomials(x.double(), degree)
                weights = torch.linalg.lstsq(features, y).solution
                residual = float((features @ weights - y).abs().mean() / y.abs().mean())
            backbone.mlp = PolynomialMap(weights.float(), degree)
        result = evaluate(model, dataset, split="test", resolution=256, out=None, views=0, progress=False)
        rows[f"degree_{degree}"] = {
            "map": "the model's MLP" if degree == 0 else f"polynomial of degree {degree}",
            "features": 0 if degree == 0 else int(features.shape[1]),
            "relative_residual": residual,
            "tip_median_mm": result["median"]["tip_error_mm"],
            "tip_worst_mm": result["worst"]["tip_error_mm"],
            "fscore_2mm": result["mean"]["fscore_2mm"],
            "last20_median_mm": result["median"]["completeness_last20_mm"],
        }
    print(f"{len(cables)} training settings; held-out settings: {len(dataset.configs('test'))}")
    print("| map | monomials | residual on training settings | tip median / worst (mm) | F@2mm (%) |")
    print("|---|---|---|---|---|")
    for r in rows.values():
        print(f"| {r['map']} | {r['features']} | {r['relative_residual']:.3f} | "
              f"{r['tip_median_mm']:.1f} / {r['tip_worst_mm']:.1f} | {r['fscore_2mm']:.1f} |")  # fmt: skip
    if args.json is not None:
        write_json(args.json, {"model": str(args.model), "data": str(args.data), "rows": rows,
                               "machine_info": machine_info("cpu")})  # fmt: skip


if __name__ == "__main__":
    main()
