"""06 - The perception adapter on a video: SurgLAT attention -> (x, y) targets -> controller.

Writes a short synthetic laparoscopic video (or takes yours), streams it through the
shipped SurgLAT checkpoint and turns every frame into the `rcmctl.Target` that
`LaparoscopeController.track` takes. The command-line equivalent is `rcmctl perceive`.

    python examples/06_perceive_video.py [--video FILE.mp4] [--frames 24]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import cv2
import numpy as np

from perception.checkpoint import SHIPPED_CHECKPOINT, load_model
from perception.data.synthetic import SyntheticConfig, render
from perception.tracker import SurgLATTracker
from rcmctl import Target


def write_synthetic_video(path: Path, frames: int, seed: int = 7) -> np.ndarray:
    """A synthetic video of the generator the shipped checkpoint was trained on (version 2);
    returns the ground-truth attention centres (T, 2) [px]."""
    video = render(seed, SyntheticConfig(frames_min=frames, frames_max=frames), version=2)
    h, w = video.frames.shape[1:3]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 25.0, (w, h))
    for frame in video.frames:
        writer.write(frame)
    writer.release()
    return video.boxes[:, :2] * np.array([w, h])  # boxes: normalised (cx, cy, w, h)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--video", type=Path, default=None, help="your video (default: synthetic)")
    ap.add_argument("--frames", type=int, default=24, help="frames of the synthetic video")
    args = ap.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        path, centres = args.video, None
        if path is None:
            path = Path(tmp) / "synthetic.mp4"
            centres = write_synthetic_video(path, args.frames)
        tracker = SurgLATTracker(load_model(SHIPPED_CHECKPOINT), color_order="bgr")
        cap = cv2.VideoCapture(str(path))
        errors, index = [], 0
        ok, frame = cap.read()
        while ok:
            out = tracker.step(frame)
            x, y = out.center_px
            target = Target.from_perception({"x": x, "y": y, "valid": out.score >= 0.05})
            if centres is not None:
                errors.append(float(np.hypot(x - centres[index, 0], y - centres[index, 1])))
            if index % 8 == 0:
                print(f"frame {index:3d}: pixel {target.pixel}, valid {target.valid}")
            index += 1
            ok, frame = cap.read()
        cap.release()
    print(
        f"{index} frames" + (f", centre error median {np.median(errors):.1f} px" if errors else "")
    )
    if index == 0:
        raise SystemExit(f"no frame read from {path}")


if __name__ == "__main__":
    main()
