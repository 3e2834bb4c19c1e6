"""Training losses (paper Eqs. 4-6). ``penetration`` holds L_in as a Warp-backed torch op."""

from .penetration import PAIRS, pair_weights, penetration_loss, penetration_loss_reference

__all__ = ["PAIRS", "pair_weights", "penetration_loss", "penetration_loss_reference"]
