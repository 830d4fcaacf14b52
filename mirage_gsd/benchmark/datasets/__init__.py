"""The benchmark's data onto disk: the released 3D-Mirage scenes and the negative photos.

* :func:`fetch_3d_mirage` puts the 468 released scenes (``<name>.json`` beside ``<name>.jpg|png``)
  in a folder, from the Hugging Face hub or from a local copy of it (``source``). A folder that
  already holds a complete copy is used as is, with no network call; a partial one is completed.
  A ``.complete`` record written after each success lists the files, so a later run can tell.
* :func:`unpack_negatives` takes only the photos out of the official Penn-Fudan and CamVid
  archives (masks, annotations and labels stay inside), one folder per data set.
* :func:`describe` turns either summary into one line for the command that called them (and a
  second naming what was refused).

What comes from a stranger's archive or folder is checked member by member, and a bad member is
refused and named, never written: regular files only (a symbolic link is never followed, a
symlink member never created), a size cap per member and in total (:data:`MAX_MEMBER_BYTES`,
:data:`MAX_TOTAL_BYTES`) from the header and again while streaming (a member that streams more
than its header says is cut off), and every image's header read from its first bytes (an image
within the pixel budget, :func:`mirage_gsd.io.image_header`) before anything is written, then
decoded (:func:`mirage_gsd.io.decode_image`) before it is kept. Nothing is written outside ``out``.

Library functions only: typed arguments in, a summary dict out, every failure a one-line
``ValueError`` that starts with the file or folder at fault. The CLI lives elsewhere.

The parts: :mod:`.checked` (the member checks every write goes through), :mod:`.mirage` (the
3D-Mirage fetch and copy), :mod:`.negatives` (the negatives archives), :mod:`.report` (the lines).
"""

from mirage_gsd.benchmark.datasets.checked import MAX_MEMBER_BYTES, MAX_TOTAL_BYTES
from mirage_gsd.benchmark.datasets.mirage import (
    MIRAGE_PATTERNS,
    MIRAGE_REPO_ID,
    RECORD_NAME,
    RELEASE_SCENES,
    MirageSummary,
    fetch_3d_mirage,
)
from mirage_gsd.benchmark.datasets.negatives import (
    NEGATIVE_ARCHIVES,
    PEOPLE_EVERY,
    NegativeArchive,
    NegativesSummary,
    unpack_negatives,
)
from mirage_gsd.benchmark.datasets.report import describe

__all__ = ["MAX_MEMBER_BYTES", "MAX_TOTAL_BYTES", "MIRAGE_PATTERNS", "MIRAGE_REPO_ID", "NEGATIVE_ARCHIVES",
           "PEOPLE_EVERY", "RECORD_NAME", "RELEASE_SCENES", "MirageSummary", "NegativeArchive", "NegativesSummary", "describe",
           "fetch_3d_mirage", "unpack_negatives"]
