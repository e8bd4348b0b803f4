"""Pictures of datasets: one episode (`dlo-data view`) and the card figures (`dlo-data plot`).

matplotlib is imported inside the functions (the `plot` extra), so importing this package is cheap.
A Foxglove layout for the MCAP shards ships beside this file (`foxglove_layout.json`).
"""

from __future__ import annotations

from pathlib import Path

FOXGLOVE_LAYOUT = Path(__file__).with_name("foxglove_layout.json")
