"""What head variety in simulated training data adds, on heads and recordings the tuning
never saw.

For each training mix of head variants (the measured KEMAR only; + its ITD scaled to a
drawn ear distance; + spherical heads; + perturbed magnitudes), simulate 8 scenes of the
Table 1 conditions (seed 1) and tune the pipeline with the project's own
cross-validated TPE (``optimize --method tpe --validate loo --min-f1 0.5``, D held at the
nominal 0.18 m: calibrating D on recordings with the robot's fan gives D near 0, see
benchmarks/README.md), then evaluate the chosen configuration, untouched, on

- a held-out simulated set (8 scenes, seed 100, other rooms and talker paths) whose heads
  are spherical heads and ITD-scaled KEMARs with ear distances of 0.14-0.22 m, and
- kemar-dev (real recordings of KEMAR, when ``../shared`` is there).

    python benchmarks/bench_sim_heads.py [--trials 300] [--work /tmp/sim_heads]
"""
import argparse
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TABLE1 = ROOT / "configs" / "simulate" / "table1.toml"
PAPER = ROOT / "configs" / "paper_best.toml"
KEMAR_DEV = ROOT.parent / "shared" / "data" / "kemar-dev"
MIXES = {
    "measured": {"measured": 1.0},
    "+ itd_jitter": {"measured": 1.0, "itd_jitter": 1.0},
    "+ spherical": {"measured": 1.0, "itd_jitter": 1.0, "spherical": 1.0},
    "+ perturbed": {"measured": 1.0, "itd_jitter": 1.0, "spherical": 1.0, "perturbed": 1.0},
}
HELD_OUT = {"spherical": 1.0, "itd_jitter": 1.0}


def torchdoa(*args) -> str:
    done = subprocess.run([sys.executable, "-m", "torchdoa", *map(str, args)], capture_output=True,
                          text=True)
    if done.returncode != 0:
        raise SystemExit(f"torchdoa {' '.join(map(str, args))} failed:\n{done.stderr}")
    return done.stdout


def config_with_variants(variants: dict, path: Path) -> Path:
    text = TABLE1.read_text()
    line = "variants = { " + ", ".join(f"{k} = {v}" for k, v in variants.items()) + " }"
    start = text.index("variants = {")
    end = text.index("\n", start)
    path.write_text(text[:start] + line + text[end:])
    return path


def simulate(variants: dict, seed: int, out: Path) -> Path:
    if not (out / "dataset.json").is_file():
        cfg = config_with_variants(variants, out.with_suffix(".toml"))
        torchdoa("simulate", "--config", cfg, "--scenes", 8, "--seed", seed, "-o", out, "--no-progress")
    return out


def scores(dataset: Path, config: Path) -> dict:
    report = json.loads(torchdoa("evaluate", dataset, "--config", config, "--json"))
    # a recording with no correct good frame has an infinite MAE ("inf" in the JSON)
    mae = [float(r["mae_deg"]) for r in report["recordings"]]
    finite = [m for m in mae if m != float("inf")]
    objectives = {k: float(v) for k, v in report["objectives"].items()}
    return {**objectives, "mean_mae_deg": sum(finite) / max(len(finite), 1),
            "n_inf": len(mae) - len(finite)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", type=int, default=300)
    ap.add_argument("--seeds", default="1", help="training-set seeds, e.g. 1,2,3")
    ap.add_argument("--work", type=Path, default=Path("/tmp/sim_heads"))
    args = ap.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    held = simulate(HELD_OUT, 100, args.work / "held_out")
    sets = {"held-out heads (sim)": held}
    if (KEMAR_DEV / "dataset.json").is_file():
        sets["kemar-dev"] = KEMAR_DEV
    seeds = [int(v) for v in args.seeds.split(",")]
    rows = []
    for name, variants in MIXES.items():
        per_seed = []
        for seed in seeds:
            tag = f"s{seed}_{'_'.join(variants)}"
            train = simulate(variants, seed, args.work / f"train_{tag}")
            cal = args.work / f"cal_{tag}.toml"
            tuned = args.work / f"tuned_{tag}.toml"
            if not tuned.is_file():
                torchdoa("calibrate", train, "--config", PAPER, "--write-config", cal)
                torchdoa("optimize", train, "--method", "tpe", "--trials", args.trials, "--seed", 0,
                         "--validate", "loo", "--min-f1", 0.5, "--config", PAPER, "--ear-distance", 0.18,
                         "--write-config", tuned, "--no-progress")
            d = [ln for ln in cal.read_text().splitlines() if ln.startswith("ear_distance_m")]
            per_seed.append((d[0].split("=")[1].strip() if d else "?",
                             {k: scores(v, tuned) for k, v in sets.items()}))
        rows.append((name, per_seed))
    print(f"\nTPE {args.trials} trials, validate loo, on 8 simulated scenes per training mix and "
          f"seed ({', '.join(map(str, seeds))}); scored on sets the tuning never saw")
    head = "| training heads | seed | D calibrated on them (m), not used | " + " | ".join(
        f"{s} joint | {s} doa (Eq. 14) | {s} mean MAE deg (recordings with none right)" for s in sets) + " |"
    print(head)
    print("|" + "---|" * (3 + 3 * len(sets)))
    for name, per_seed in rows:
        for seed, (d, res) in zip(seeds, per_seed, strict=True):
            cells = " | ".join(f"{r['joint']:.3f} | {r['doa']:.3f} | {r['mean_mae_deg']:.1f} ({r['n_inf']})"
                               for r in res.values())
            print(f"| {name} | {seed} | {d} | {cells} |")
        means = " | ".join(
            f"{sum(r[1][k]['joint'] for r in per_seed) / len(per_seed):.3f} | "
            f"{sum(r[1][k]['doa'] for r in per_seed) / len(per_seed):.3f} | "
            f"{sum(r[1][k]['mean_mae_deg'] for r in per_seed) / len(per_seed):.1f}" for k in sets)
        print(f"| {name} | mean | | {means} |")


if __name__ == "__main__":
    main()
