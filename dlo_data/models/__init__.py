"""Reference consumers of dlo-data datasets: the paper's ForwardDLO model, its trainer, open-loop
evaluation and planning-throughput benchmark (paper Sec. IV-B, V-A, V-C).

Everything here needs torch (the `torch` extra); `import dlo_data` never imports this package.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

__all__ = ["ForwardDLO", "ForwardDLOConfig", "Belief"]

if TYPE_CHECKING:  # pragma: no cover
    from dlo_data.models.forwarddlo import Belief, ForwardDLO, ForwardDLOConfig


def __getattr__(name: str) -> Any:
    if name in __all__:
        from dlo_data.models import forwarddlo

        return getattr(forwarddlo, name)
    raise AttributeError(f"module 'dlo_data.models' has no attribute {name!r}")
