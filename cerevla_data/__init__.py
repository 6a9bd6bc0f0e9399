"""CereVLA core: LeRobot episodes -> Parquet tables, the SO-101 MuJoCo twin, replay labelling.

Nothing here imports torch at import time (docs/architecture.md, section 1): this package must install and import on
Python 3.11 and 3.12, with numpy 1.26 or 2.x.
"""

__version__ = "0.1.0"
