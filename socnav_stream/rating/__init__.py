"""The rating loop's front and back: a web app where invited people rate archived episodes (SN26_SPEC §H),
the export of their answers as the paper's rater files (§A.9) for `socnav raters/label/split/train`, a
rating queue that picks what to rate next, and offline re-scoring of the backlog with a new model.

Modules: `assign` (§H.2 assignment: contexts balanced by category, controls and repeats at fixed positions),
`store` (the catalogue's rating tables), `service` (pages, items, answers; no HTTP), `app` (Starlette +
static HTML/JS; needs the `rate` extra), `export` (rater files, status), `queue` (strategies), `rescore`.
"""

from socnav_stream.rating.assign import CATEGORIES, ContextSampler, Item, category
from socnav_stream.rating.service import RatingService, ServeConfig
from socnav_stream.rating.store import RatingStore

__all__ = ["CATEGORIES", "ContextSampler", "Item", "RatingService", "RatingStore", "ServeConfig", "category"]
