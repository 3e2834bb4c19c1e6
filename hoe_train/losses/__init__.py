"""Training losses (paper Eqs. 4-6). ``penetration`` holds L_in as a Warp-backed torch op."""

import lazy_loader as _lazy

__getattr__, __dir__, __all__ = _lazy.attach(
    __name__,
    submod_attrs={
        "penetration": ["PAIRS", "pair_weights", "penetration_loss", "penetration_loss_reference"],
    },
)
