"""`softnerf view`: an interactive viewer of a self-model in the browser, served by viser.

- `app`: what the page shows and what its controls do (`ViewerApp`), through the `UI` adapter;
- `ui`: the adapter: `ViserUI` (viser, imported lazily: `pip install softnerf[viewer]`) and
  `RecordingUI` (in memory: tests and benchmarks, no browser);
- `commands`: the `softnerf view` command.
"""

from softnerf.viewer.app import MeshScheduler, ViewerApp, ViewerSettings, body_tip, load_inputs
from softnerf.viewer.ui import UI, RecordingUI, ViserUI

__all__ = [
    "UI",
    "MeshScheduler",
    "RecordingUI",
    "ViewerApp",
    "ViewerSettings",
    "ViserUI",
    "body_tip",
    "load_inputs",
]
