"""Write the bundled sample request of ``crt6d predict --sample`` from one ``crt6d synth`` image.

    crt6d synth --models ../shared/lmo/models --out /tmp/lmo_test --scenes 10 --images-per-scene 5 --seed 1001 --rgb-format jpg
    python scripts/make_sample_request.py /tmp/lmo_test --scene 000001 --image 0 --window 640 480

(the bundled sample: the 8 LM-O objects of the default model, from the held-out synthetic test split)

writes client/samples/sample.png and client/samples/sample_request.json (its camera and the ground-truth
visible boxes as detections; no "image" key, so the client reads sample.png). To stay small (< 300 KB; the
sensor-noise renders do not compress) the image is cut to a ``--window`` around the objects: an integer
shift, so the camera only changes by cx -= x0, cy -= y0 and the boxes by the same offset.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

OUT = Path(__file__).resolve().parents[1] / "client" / "samples"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("dataset", type=Path, help="a crt6d synth output folder")
    p.add_argument("--scene", default="000000")
    p.add_argument("--image", type=int, default=0)
    p.add_argument("--window", type=int, nargs=2, default=(384, 288), metavar=("W", "H"))
    p.add_argument("--min-visib", type=float, default=0.3, help="skip instances less visible than this")
    args = p.parse_args(argv)
    scene = args.dataset / args.scene
    key = str(args.image)
    cam = json.loads((scene / "scene_camera.json").read_text())[key]
    gts = json.loads((scene / "scene_gt.json").read_text())[key]
    infos = json.loads((scene / "scene_gt_info.json").read_text())[key]
    detections = [
        {"obj_id": int(gt["obj_id"]), "bbox": [float(v) for v in info["bbox_visib"]], "score": 1.0}
        for gt, info in zip(gts, infos)
        if info.get("visib_fract", 1.0) >= args.min_visib and info["bbox_visib"][2] > 0 and info["bbox_visib"][3] > 0
    ]
    import cv2
    import numpy as np

    rgb = sorted((scene / "rgb").glob(f"{args.image:06d}.*"))
    if not rgb:
        p.error(f"no rgb/{args.image:06d}.* in {scene}")
    image = cv2.imread(str(rgb[0]), cv2.IMREAD_UNCHANGED)
    H, W = image.shape[:2]
    ww, wh = min(args.window[0], W), min(args.window[1], H)
    boxes = np.array([d["bbox"] for d in detections]).reshape(-1, 4)
    cx = (boxes[:, 0].min() + (boxes[:, 0] + boxes[:, 2]).max()) / 2 if len(boxes) else W / 2
    cy = (boxes[:, 1].min() + (boxes[:, 1] + boxes[:, 3]).max()) / 2 if len(boxes) else H / 2
    x0 = int(np.clip(round(cx - ww / 2), 0, W - ww))
    y0 = int(np.clip(round(cy - wh / 2), 0, H - wh))
    K = [float(v) for v in cam["cam_K"]]
    K[2] -= x0
    K[5] -= y0
    for d in detections:
        d["bbox"][0] -= x0
        d["bbox"][1] -= y0
    request = {
        "request_id": f"sample-{args.dataset.name}-{args.scene}-{args.image:06d}",
        "camera": {"K": K},
        "detections": detections,
        "options": {"trace": False},
    }
    OUT.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(OUT / "sample.png"), image[y0:y0 + wh, x0:x0 + ww], [cv2.IMWRITE_PNG_COMPRESSION, 9])
    (OUT / "sample_request.json").write_text(json.dumps(request, indent=1) + "\n")
    print(f"{OUT / 'sample.png'} ({(OUT / 'sample.png').stat().st_size} bytes), {len(detections)} detections")
    return 0


if __name__ == "__main__":
    sys.exit(main())
