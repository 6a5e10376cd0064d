"""Mask learners behind one interface (`MaskLearner`): con (CMI), sco (Gumbel + L1), cit (CI tests)."""

from latent_ecl.ecl.masks.base import MaskLearner
from latent_ecl.ecl.masks.cit import CitMask
from latent_ecl.ecl.masks.con import ConMask, conditional_mutual_information
from latent_ecl.ecl.masks.sco import ScoMask

KINDS = ("con", "sco", "cit")

__all__ = ["KINDS", "MaskLearner", "ConMask", "ScoMask", "CitMask", "conditional_mutual_information"]
