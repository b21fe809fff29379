"""Cut the package's example dataset from kemar-dev (run once, by hand).

    python scripts/make_example_dataset.py ../shared/data/kemar-dev torchdoa/data/example
"""
import sys
from pathlib import Path

from torchdoa.dataset import Dataset, Labels, Recording, load_dataset, write_dataset

PICK = {"r01": 24.0, "r03": 24.0, "r05": 24.0}  # one of each weight, about 24 s each


def cut(rec: Recording, seconds: float) -> Recording:
    rows = [r for r in rec.labels.rows() if r[1] <= seconds]
    end = max(rows[-1][1] + 0.6, seconds) if rows else seconds
    n = int(round(min(end, rec.duration_s) * rec.sample_rate))
    return Recording(rec.id, rec.audio[:, :n].clone(), rec.sample_rate, Labels.from_rows(rows),
                     rec.split, rec.weight, f"first {n / rec.sample_rate:.1f} s of kemar-dev "
                     f"{rec.id}: {rec.notes}")


def main(src: str, dst: str) -> None:
    ds = load_dataset(src)
    recs = [cut(r, PICK[r.id]) for r in ds.recordings if r.id in PICK]
    out = Dataset("torchdoa-example", ds.sample_rate, recs, ds.ear_distance_m)
    path = write_dataset(out, dst)
    size = sum(p.stat().st_size for p in Path(dst).iterdir())
    print(f"wrote {path}: {len(recs)} recordings, {size / 1e6:.2f} MB")


if __name__ == "__main__":
    main(*sys.argv[1:3])
