"""One config vocabulary: a model's config takes the run config's (TrainConfig's) names for what they share.

Each model's config dataclass (:class:`~training.method.models.decision_transformer.PolicyConfig`,
:class:`~training.method.models.plan_coder.PlanCoderConfig`,
:class:`~training.method.models.return_critic.CriticConfig`) names a field exactly as the TrainConfig field
that sets it, so building one from a run is a plain copy of the same-named fields
(:meth:`FromTrainConfig.from_train_config`) and no hop renames anything. TrainConfig's names stay
fixed (they are in the ledger's config hash and users' ``--set`` keys), so a model field that means
something else must never take a TrainConfig name: tests/test_models.py lists each config's shared
fields, so a new field on either side that collides is noticed.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, Any, Self

if TYPE_CHECKING:  # the models are below the run config (training/config.py imports training/config_choices.py)
    from training.config import TrainConfig


class FromTrainConfig:
    """Mixin for a model config dataclass: build it from a run's TrainConfig by field name."""

    @classmethod
    def shared_fields(cls, train_config: TrainConfig | type[TrainConfig]) -> set[str]:
        """The fields of this config that a TrainConfig sets (same name)."""
        return {f.name for f in dataclasses.fields(cls)} & {f.name for f in dataclasses.fields(train_config)}

    @classmethod
    def from_train_config(cls, cfg: TrainConfig, **given: Any) -> Self:
        """This config with every shared field copied from ``cfg``; ``given``: the fields the data decides
        (``obs_dim``, ``act_dim``) and any the run decides otherwise (plain DT: no plan token)."""
        copied = {name: getattr(cfg, name) for name in cls.shared_fields(cfg) if name not in given}
        return cls(**copied, **given)
