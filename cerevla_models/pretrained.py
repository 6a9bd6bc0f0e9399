"""One base for the project's trained models, LeRobot-style: a folder holds `config.json` (a typed
dataclass, its `type` naming the model), `model.safetensors` and, where the model standardizes its
inputs, `normalization.json`. No pickle anywhere a robot loads.

- `PretrainedConfig`: a model config's JSON round trip (unknown keys refused, lists back to
  tuples) and the registry of model types (`PretrainedConfig.registry`, `kind_of(folder)`).
- `PretrainedModel`: `save_pretrained(dir)` / `from_pretrained(dir)` for an `nn.Module` with a
  `cfg` of its `config_class` and, where it has them, normalization stats.
- `TrainConfig`: the optimizer and determinism settings every training loop here shares, and
  `reproducible(threads)`, the context every loop trains in.

A broken folder is one `InputError` naming it, never a traceback.
"""

from __future__ import annotations

import dataclasses
import json
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Iterator, Mapping

import numpy as np

from cerevla_data.atomic import atomic_path, write_json
from cerevla_data.errors import InputError

CONFIG_NAME = "config.json"
WEIGHTS_NAME = "model.safetensors"
STATS_NAME = "normalization.json"


class PretrainedConfig:
    """Mixin of a model's config dataclass; a subclass sets `type` and is registered under it."""

    type: ClassVar[str] = ""
    title: ClassVar[str] = ""  # how messages name the model (default: its type)
    registry: ClassVar[dict[str, type]] = {}

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        if cls.__dict__.get("type"):
            PretrainedConfig.registry[cls.type] = cls

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]):
        d = dict(d)
        kind = d.pop("type", cls.type)  # folders written before the type was recorded have none
        if kind != cls.type:
            raise ValueError(f"a {kind} config, not {cls.type}")
        unknown = set(d) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise ValueError(f"unknown {cls.type} config keys: {', '.join(sorted(unknown))}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})

    def save(self, path: Path) -> None:
        write_json({"type": self.type, **self.to_dict()}, path)

    @classmethod
    def load(cls, path: Path):
        return cls.from_dict(json.loads(Path(path).read_text()))


def kind_of(path: Path) -> str | None:
    """The model type a checkpoint folder's config names (None where it names none)."""
    try:
        return json.loads((Path(path) / CONFIG_NAME).read_text()).get("type")
    except (OSError, ValueError, AttributeError):
        return None


class PretrainedModel:
    """Mixin of an `nn.Module` with `self.cfg` (a `config_class`) and optional normalization stats.

    A subclass with stats sets `stat_keys` and implements `get_stats()` / `set_stats(stats)`."""

    config_class: ClassVar[type]
    stat_keys: ClassVar[tuple[str, ...]] = ()
    weights_metadata: ClassVar[dict[str, str] | None] = None

    def get_stats(self) -> Mapping[str, Any]:
        return {}

    def set_stats(self, stats: Mapping[str, np.ndarray]) -> None:
        pass

    def save_pretrained(self, out: str | Path) -> None:
        from safetensors.torch import save_file  # the models extra, as torch itself

        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        with atomic_path(out / WEIGHTS_NAME) as tmp:
            save_file({k: v.detach().cpu().contiguous() for k, v in self.state_dict().items()}, str(tmp),
                      metadata=self.weights_metadata)
        self.cfg.save(out / CONFIG_NAME)
        if self.stat_keys:
            write_json({k: [float(x) for x in np.ravel(np.asarray(v))] for k, v in self.get_stats().items()},
                       out / STATS_NAME)

    @classmethod
    def from_pretrained(cls, path: str | Path, device: str = "cpu"):
        from safetensors import SafetensorError
        from safetensors.torch import load_file

        path = Path(path)
        what = cls.config_class.title or cls.config_class.type
        if not path.is_dir():
            raise InputError(path, f"no such {what} checkpoint folder")
        for name in (WEIGHTS_NAME, CONFIG_NAME) + ((STATS_NAME,) if cls.stat_keys else ()):
            if not (path / name).is_file():
                raise InputError(path, f"not a {what} checkpoint: missing {name}")
        try:
            model = cls(cls.config_class.load(path / CONFIG_NAME))
            if cls.stat_keys:
                raw = json.loads((path / STATS_NAME).read_text())
                missing = [k for k in cls.stat_keys if k not in raw]
                if missing:
                    raise KeyError(f"normalization lacks {', '.join(missing)}")
                model.set_stats({k: np.asarray(raw[k], dtype=np.float64) for k in cls.stat_keys})
            model.load_state_dict(load_file(str(path / WEIGHTS_NAME), device=device))
        except (ValueError, KeyError, RuntimeError, TypeError, OSError, SafetensorError) as err:
            raise InputError(path, f"unreadable {what} checkpoint ({type(err).__name__}: "
                                   f"{' '.join(str(err).split())[:160]})") from None
        return model.to(device).eval()


@dataclass
class TrainConfig:
    """What every training loop here takes; a model's own train config adds to it and sets its defaults."""

    steps: int = 2000
    batch_size: int = 512
    lr: float = 1e-3
    weight_decay: float = 1e-4
    grad_clip: float = 1.0
    seed: int = 0
    threads: int | None = 1  # torch intra-op threads while training (None: leave as is)


@contextmanager
def reproducible(threads: int | None) -> Iterator[None]:
    """Deterministic kernels and a fixed thread count (float reductions depend on the split),
    restored afterwards so a library caller's settings survive."""
    import torch  # the models extra

    prev_det, prev_threads = torch.are_deterministic_algorithms_enabled(), torch.get_num_threads()
    torch.use_deterministic_algorithms(True)
    if threads:
        torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.use_deterministic_algorithms(prev_det)
        torch.set_num_threads(prev_threads)
