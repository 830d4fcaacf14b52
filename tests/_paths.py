"""Where the shared fixture lies: ``shared/`` beside the checkout (CI and sessions), or
``$MIRAGE_FIXTURES`` when set."""

import os
from pathlib import Path

FIXTURE_ROOT = Path(
    os.environ.get("MIRAGE_FIXTURES", Path(__file__).resolve().parents[2] / "shared" / "fixtures")
) / "mirage_small"

if not FIXTURE_ROOT.is_dir():  # fail loudly: a missing fixture must not turn into skipped tests
    raise FileNotFoundError(f"{FIXTURE_ROOT}: shared benchmark fixture not found (set MIRAGE_FIXTURES)")
