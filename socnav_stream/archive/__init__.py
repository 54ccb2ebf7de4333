"""The episode archive: a contract, like `wire/`. Nothing outside this package builds an archive path.

Layout (`layout.Layout`, the only code that knows paths; day = UTC date the episode opened):

    <root>/<fleet>/<robot>/<YYYY-MM-DD>/<episode>.mcap.active              open episode: the journal
    <root>/<fleet>/<robot>/<YYYY-MM-DD>/<episode>.mcap.active.recovering  journal being recovered
    <root>/<fleet>/<robot>/<YYYY-MM-DD>/<episode>.mcap                    closed episode (final)
    <root>/<fleet>/<robot>/<YYYY-MM-DD>/<episode>.json                    its SocNav trajectory
    <root>/<fleet>/<robot>/<YYYY-MM-DD>/.scores/<episode>/<model id>.json score records
    <root>/<fleet>/<robot>/<YYYY-MM-DD>/.rejected/<episode>.json          episode not archived (record)
    <dir>/<name>.<random hex>.tmp                                         a write in progress

Naming: fleet, robot, episode and model ids are `wire.keys.check_id` ids (full match of
[A-Za-z0-9][A-Za-z0-9_.-]{0,63}, no "..", no archive suffix such as `.mcap`, `.json`, `.score.`, `.tmp`
anywhere, no reserved name). So every file name maps back to one id (`Layout.parse`), and `.scores`,
`.rejected` and temp files are out of reach of any id. `Layout.claim` never reuses an id that already has
files for that robot on any day: a reused id (a robot counting its runs from 1 again) is stored as
`<id>-2`, `<id>-3`, ... and the returned `EpisodeRef` carries the id used.

Crash safety: an open episode is written unchunked to its `.active` journal, handed to the OS at least
every `flush_interval` s (a kill -9 loses at most that); every value is checked before any byte of its
record is written (`ArchiveError` names the field), so the journal is always a readable prefix. Close, in
two phases: (A, `EpisodeWriter.commit`) the `socnav.close` metadata is appended to the journal and handed to
the OS, then the trajectory JSON is written by temp file + fsync + rename: the JSON is the commit point, the
episode is closed from then on (`Layout.committed`); (B, `EpisodeWriter.finalize`, possibly moments later
on another thread) scene messages + trajectory attachment + summary, fsync, then `.active` → `.mcap`.
Between the two, `Layout.closed_mcap` gives the journal (read the trajectory from the JSON) and
`Layout.iter_closed` does not list the episode yet. A journal whose JSON exists is a committed close:
recovery finishes its MCAP (the JSON's bytes as attachment; the close metadata from the journal, else
rebuilt from the JSON) and never resumes it. Recovery (`Layout.iter_active`) sees only regular files of
its own naming; a bad entry is skipped.

Immutable: a `.mcap` and its `.json` are never rewritten after close. Scores (and later facts) live in
score records (`scores.ScoreStore`) and the catalogue, never in the MCAP. No lock files are used.

Channels: `/<stream>` per wire stream (JSON, with the JSON Schema of its message), `/rejected` (the raw
bytes of payloads that failed validation, schema-less, message encoding application/octet-stream, up to
a per-episode byte budget) with `/rejected/info` (JSON: key, reason, field, kind, size, stored; same
MCAP sequence number), and foreign channels such as Foxglove scene topics (`EpisodeWriter.add_foreign`).
Log time = aggregator receive time (ns since the epoch); publish time = the sample's `t`.

File modes: every file 0644 and every directory 0755 by default, set exactly (umask-independent);
configurable with `Layout(root, file_mode=..., dir_mode=...)`. Open file descriptors are bounded
(`Layout(max_open_files=256)`): idle journals are closed and reopened for append when written again.
"""

from __future__ import annotations

from socnav_stream.archive.layout import EpisodeRef, Layout
from socnav_stream.archive.reader import (
    ArchivedSample,
    ReadEpisode,
    decoded_samples,
    read_episode,
    rebuild_trajectory,
    trajectory_from_mcap,
)
from socnav_stream.archive.scores import ScoreStore
from socnav_stream.archive.writer import REJECTED, TRAJECTORY_ATTACHMENT, EpisodeWriter, ForeignMessage
from socnav_stream.errors import ArchiveError

__all__ = ["REJECTED", "TRAJECTORY_ATTACHMENT", "ArchiveError", "ArchivedSample", "EpisodeRef", "EpisodeWriter",
           "ForeignMessage", "Layout", "ReadEpisode", "ScoreStore", "decoded_samples", "read_episode",
           "rebuild_trajectory", "trajectory_from_mcap"]
