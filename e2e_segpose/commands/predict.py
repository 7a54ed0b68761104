"""``segpose predict CKPT IMAGE... --out DIR``: poses as JSON and the paper's Fig. 3 rows as PNG."""

from __future__ import annotations

import argparse

from e2e_segpose.commands._shared import counted


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("predict", help="estimate poses in images; JSON + figures")
    parser.add_argument("checkpoint", help="checkpoint.pt written by segpose train / finetune")
    parser.add_argument("images", nargs="+", help="RGB image files")
    parser.add_argument("--out", required=True, help="folder for poses.json and the figures")
    parser.add_argument("--strategy", default="B-10", help="fusion strategy: NF, HC, B-n, wpnp (default B-10)")
    parser.add_argument("--camera", default=None, help="fx,fy,cx,cy of the images (default: the training camera)")
    parser.add_argument("--device", default=None, help="torch device (default: cuda if available)")
    parser.set_defaults(func=run)


def _parse_camera(text: str):
    from e2e_segpose.geometry import intrinsics_matrix

    try:
        fx, fy, cx, cy = (float(v) for v in text.split(","))
    except ValueError as exc:
        raise ValueError(f"--camera must be fx,fy,cx,cy (four numbers), got {text!r}") from exc
    return intrinsics_matrix(fx, fy, cx, cy)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from tqdm import tqdm

    from e2e_segpose.data.image_io import read_image
    from e2e_segpose.device import select_device
    from e2e_segpose.predict import Predictor, write_predictions

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    images = [read_image(p) for p in args.images]  # fail early, naming the unreadable file
    K = size = None
    if args.camera is not None:
        K = _parse_camera(args.camera)
        sizes = {im.shape[1::-1] for im in images}
        if len(sizes) != 1:
            raise ValueError(f"--camera is one camera, but the images have several sizes: {sorted(sizes)}")
        size = sizes.pop()
    predictor = Predictor.from_checkpoint(args.checkpoint, K, size, device=str(select_device(args.device)))
    predictions = {}
    for path, image in tqdm(list(zip(args.images, images)), desc="predict"):
        name = Path(path).stem
        predictions[Path(path).name] = predictor.predict(
            image, args.strategy, figure=out / f"{name}_fig3.png", title=f"{Path(path).name} ({args.strategy})"
        )
    write_predictions(predictions, out / "poses.json")
    print(
        f"{counted(sum(len(v) for v in predictions.values()), 'pose')} in {counted(len(images), 'image')}; "
        f"written to {out}/poses.json and {out}/*_fig3.png"
    )
    return 0
