"""Refine a BOP results file (any method's output in, refined output out).

    python samples/refine_bop_file.py --dataset ../shared/data/lmo_real_frame \
        --results ../shared/data/lmo_real_frame/inits/megapose_lmo_scene2_im3.csv --out out/sample_bop
"""

import argparse
from pathlib import Path

import scflow2
from scflow2.refine_bop import refine_bop


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--results", required=True)
    ap.add_argument("--out", required=True, help="folder: refined.csv and overlays/ are written there")
    ap.add_argument("--model", default=None)
    args = ap.parse_args()
    refiner = scflow2.PoseRefiner.from_onnx(args.model or scflow2.default_model_dir())
    out = Path(args.out)
    rows = refine_bop(refiner, Path(args.dataset), Path(args.results), out / "refined.csv", overlay_dir=out / "overlays")
    print(f"refined {len(rows)} estimates -> {out / 'refined.csv'}")


if __name__ == "__main__":
    main()
