"""Writes examples/quickstart.ipynb (unexecuted) from the cells below: `python examples/make_quickstart.py`.
tests/test_notebook.py executes the notebook on the pretrained model."""

from pathlib import Path

import nbformat

CELLS = [
    (
        "md",
        """# SoftNeRF quick start: the pretrained self-model

Load the pretrained `fast` model of the simulated 4-cable trunk (`models/trunk_fast/`, see its
`MODEL_CARD.md`), query its signed distance, mesh it, and plan cable lengths for a target shape.
No training and no dataset are needed.""",
    ),
    (
        "code",
        """from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

from softnerf import SelfModel
from softnerf.tasks.planning import PlanConfig, centerline_errors, centerline_from_mesh, plan

root = next(p for p in (Path.cwd(), *Path.cwd().parents) if (p / "models" / "trunk_fast").is_dir())
model = SelfModel.load(root / "models" / "trunk_fast" / "model.pt")
print(model.method, model.cable_names)
print("cable length range (m):", model.cable_length_range.tolist())""",
    ),
    (
        "md",
        """## The signed distance

`model.sdf(points, cable_lengths)`: metres in, metres out; negative inside the body. Along the rest
axis (+X from the base) of a trunk with every cable at mid-range:""",
    ),
    (
        "code",
        """lo, hi = model.cable_length_range[:, 0], model.cable_length_range[:, 1]
rest = (lo + hi) / 2
x = np.linspace(0.0, 0.24, 9)
points = np.stack([x, np.zeros_like(x), np.zeros_like(x)], axis=-1)
for xi, d in zip(x, model.sdf(points, rest)):
    print(f"x = {xi * 100:5.1f} cm   sdf = {d * 1000:7.2f} mm")""",
    ),
    (
        "md",
        """## Meshes for two cable settings

Shortening cable 0 (at +Y) bends the trunk toward +Y. `model.mesh` is marching cubes on the zero
level set, in metres (a `trimesh.Trimesh`).""",
    ),
    (
        "code",
        """bent = rest.copy()
bent[0] = lo[0] + 0.15 * (hi[0] - lo[0])
meshes = {"every cable at mid-range": model.mesh(rest, resolution=96),
          "cable 0 shortened": model.mesh(bent, resolution=96)}
fig, axes = plt.subplots(1, 2, figsize=(9, 4), subplot_kw={"projection": "3d"})
for ax, (title, mesh) in zip(axes, meshes.items()):
    v, f = mesh.vertices, mesh.faces
    ax.plot_trisurf(v[:, 0], v[:, 1], v[:, 2], triangles=f, color="0.7", linewidth=0)
    ax.set_title(title)
    ax.set_xlim(0, 0.22)
    ax.set_ylim(-0.11, 0.11)
    ax.set_zlim(-0.11, 0.11)
    ax.view_init(elev=80, azim=-90)
plt.show()
for title, mesh in meshes.items():
    print(f"{title}: {len(mesh.faces)} faces, tip at x = {mesh.vertices[:, 0].max() * 100:.1f} cm, "
          f"y = {mesh.vertices[mesh.vertices[:, 0].argmax(), 1] * 100:.1f} cm")""",
    ),
    (
        "md",
        """## Planning: cable lengths for a target shape

The target is the centreline of the bent mesh above; the planner sees only that curve and searches the
cable lengths whose predicted body covers it (sampling, then a gradient refinement). A short search
here; `softnerf plan` runs the full one.""",
    ),
    (
        "code",
        """target = centerline_from_mesh(meshes["cable 0 shortened"])
result = plan(model, target, PlanConfig(samples=200, rounds=4, refine_steps=20))
print("planned cable lengths (mm):", np.round(result.cable_lengths * 1000, 1))
print("the bent setting (mm):     ", np.round(bent * 1000, 1))
print(f"largest predicted SDF at the target points: {result.max_sdf * 1000:.1f} mm (< 0.5: all inside)")
achieved = centerline_from_mesh(model.mesh(result.cable_lengths, resolution=96))
errors = centerline_errors(achieved, target)
print("the plan's predicted centreline vs the target (mm):",
      {k: round(v, 1) for k, v in errors.items()})""",
    ),
]


def build() -> nbformat.NotebookNode:
    nb = nbformat.v4.new_notebook()
    nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
    for kind, src in CELLS:
        cell = nbformat.v4.new_markdown_cell if kind == "md" else nbformat.v4.new_code_cell
        nb.cells.append(cell(src))
    return nb


if __name__ == "__main__":
    out = Path(__file__).with_name("quickstart.ipynb")
    nbformat.write(build(), out)
    print(f"wrote {out}")
