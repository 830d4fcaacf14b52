"""What the guarded decoder's header check costs per image read.

For a Mirage World render (192x256 PNG) and a 1920x1080 JPEG (random pixels, so neither
compresses away) it times, as medians over ``--repeats`` reads after one warm-up:
- the read without a header check (the file's bytes, the truncation check, ``cv2.imdecode``);
- :func:`mirage_gsd.io.decode_image` (the same after :func:`~mirage_gsd.io.image_header`);
- :func:`~mirage_gsd.io.image_header` alone (PIL's header, no pixel decoded);
- and the OpenCV thread count (``cv2.getNumThreads()``).
Run: .venv/bin/python bench/image_decoder.py [--repeats 200] [--threads 1]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def _median_ms(read, path: Path, repeats: int) -> float:
    read(path)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        read(path)
        times.append(time.perf_counter() - start)
    return statistics.median(times) * 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=200)
    parser.add_argument("--threads", type=int, default=1, help="OpenCV threads (default 1: a shared machine)")
    args = parser.parse_args()

    import cv2
    import numpy as np

    from mirage_gsd.io import check_complete, decode_image, image_header

    cv2.setNumThreads(args.threads)

    def unchecked(path: Path):
        data = path.read_bytes()
        check_complete(path, data)
        return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)

    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as folder:
        files = {"192x256 PNG": Path(folder) / "render.png", "1920x1080 JPEG": Path(folder) / "photo.jpg"}
        cv2.imwrite(str(files["192x256 PNG"]), rng.integers(0, 256, (192, 256, 3), dtype=np.uint8))
        cv2.imwrite(str(files["1920x1080 JPEG"]), rng.integers(0, 256, (1080, 1920, 3), dtype=np.uint8))
        for name, path in files.items():
            repeats = args.repeats if path.suffix == ".png" else max(args.repeats // 10, 5)
            before = _median_ms(unchecked, path, repeats)
            guarded = _median_ms(decode_image, path, repeats)
            header = _median_ms(image_header, path, repeats)
            print(f"{name}: unchecked read {before:.3f} ms, decode_image {guarded:.3f} ms "
                  f"(+{guarded - before:.3f} ms), image_header alone {header:.3f} ms ({repeats} reads)")
    print(f"cv2.getNumThreads() = {cv2.getNumThreads()}")


if __name__ == "__main__":
    main()
