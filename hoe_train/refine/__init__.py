"""Stability-driven refinement (paper Sec. 3.2): the stability cost, the iterative sampler, the
worker processes, scene files and ``hoe-refine``; the engines it simulates on live in
:mod:`hoe_train.physics`.

    from hoe_train.refine import RefineConfig, refine_states
    report = refine_states(scenes, RefineConfig())

Every name here is imported on first use (``lazy_loader``), so importing this package stays
light.
"""

import lazy_loader as _lazy

__getattr__, __dir__, __all__ = _lazy.attach(
    __name__,
    submod_attrs={
        "config": ["CostConfig", "RefineConfig", "SamplerConfig", "TERMS"],
        "cost": ["StabilityCost", "stability_cost"],
        "sampler": ["RefineResult", "refine"],
        "service": ["RefineReport", "refine_states"],
        "workers": ["SceneResult", "WorkerError"],
    },
)
