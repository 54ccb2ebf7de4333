"""Rating tools (SN26_SPEC §F): rater quality, selection, labelling and splitting.

Modules: `controls` (the control design), `quality` (§F.2–§F.5), `select` (§F.6), `label` (§F.7),
`split` (§F.8) and `cli` (`register(sub)` for the `socnav` command). scikit-learn and matplotlib belong to
the optional analysis install and are imported only inside the functions that use them.
"""

from socnav_stream.ratings.controls import PAPER, Control, ControlDesign, load_design

__all__ = ["PAPER", "Control", "ControlDesign", "load_design"]
