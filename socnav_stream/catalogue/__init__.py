"""The episode catalogue: a queryable index of the archive in SQLite (default) or PostgreSQL.

    cat = Catalogue.open(archive_root)                 # <root>/catalogue.sqlite, WAL mode
    cat = Catalogue.open("postgresql://user@host/db", archive_root=root)
    cat.record_closed(episode_closed)                  # at close (EpisodeClosed or its dict)
    cat.mark_announced(fleet, robot, episode)          # after each (re-)announcement
    cat.record_score(score_result)                     # on every score record
    cat.unscored(model_id, older_than=30)              # what to re-announce
    cat.query(fleet=..., score_below=..., ...)         # `socnav ls`
    cat.rebuild(Layout(root)) / cat.sync(layout)       # from the files, at any time
    cat.prune(layout, older_than_days=..., max_size=..., dry_run=True)
"""

from socnav_stream.catalogue.core import SQLITE_NAME, Catalogue, EpisodeRow, RebuildReport, sha256_file
from socnav_stream.catalogue.prune import PrunePlan, parse_size
from socnav_stream.catalogue.schema import MIGRATIONS, SCHEMA_VERSION

__all__ = ["MIGRATIONS", "SCHEMA_VERSION", "SQLITE_NAME", "Catalogue", "EpisodeRow", "PrunePlan", "RebuildReport",
           "parse_size", "sha256_file"]
