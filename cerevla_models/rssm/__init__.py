"""The RSSM behind H1 (paper, eq:belief / eq:h1_score): model, training, and the H1 provider.

`register()` makes `make_h1("rssm:DIR")` (and `cerevla-data label --governor.h1 rssm:DIR`) build an
`RSSMH1` from a checkpoint folder written by `cerevla-models train-rssm`. Importing this
package registers it.
"""

from __future__ import annotations

from cerevla_data.labels.h1 import register_h1
from cerevla_models.rssm.configuration_rssm import RSSMConfig, RSSMTrainConfig
from cerevla_models.rssm.modeling_rssm import RSSMModel
from cerevla_models.rssm.provider import RSSMH1

__all__ = ["RSSMConfig", "RSSMTrainConfig", "RSSMModel", "RSSMH1", "register"]


def from_spec(arg: str) -> RSSMH1:
    """The `rssm:DIR` H1 provider (entry point `cerevla.h1_providers` in pyproject.toml)."""
    return RSSMH1.from_dir(arg)


def register() -> None:
    """Register the "rssm" kind with cerevla_data's H1 factory (idempotent)."""
    register_h1("rssm", from_spec)


register()
