"""Read local LeRobot datasets (codebase v2.1 and v3.0) with pyarrow, and convert them to `frames`."""

from cerevla_data.lerobot_io.convert import convert
from cerevla_data.lerobot_io.mapping import Mapping, detect, parse_overrides
from cerevla_data.lerobot_io.meta import DatasetMeta, read_meta

__all__ = ["DatasetMeta", "Mapping", "convert", "detect", "parse_overrides", "read_meta"]
