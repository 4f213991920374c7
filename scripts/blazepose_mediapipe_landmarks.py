"""MediaPipe's own BlazePose landmarks on a few images, for tests/test_blazepose.py.

ppacap transcribes MediaPipe's pose graphs (ppacap/perception/blazepose.py); this records what
mediapipe 0.10.21 itself finds (``mediapipe.solutions.pose``, model complexity 1 = full, static
images, so the detector runs on each) on Grace Hopper's photo that matplotlib ships and on four
renders of ppacap's simulated actor at 3 m (``ppacap.sim.views.actor_views``, D435 640 x 480), and
stores the 33 landmarks (x, y in MediaPipe's pixels = normalized x width, visibility) in
``tests/data/blazepose/mediapipe_landmarks.npz``. mediapipe 0.10.21 needs numpy < 2, so it runs
in a throw-away environment; the images come from ppacap's, in two steps (repository root):

    python scripts/blazepose_mediapipe_landmarks.py images /tmp/blazepose-images.npz
    python3.11 -m venv /tmp/mp-venv
    /tmp/mp-venv/bin/pip install --no-deps mediapipe==0.10.21
    /tmp/mp-venv/bin/pip install 'numpy<2' 'protobuf<5' absl-py attrs flatbuffers opencv-contrib-python-headless matplotlib
    /tmp/mp-venv/bin/python scripts/blazepose_mediapipe_landmarks.py landmarks /tmp/blazepose-images.npz \\
        tests/data/blazepose/mediapipe_landmarks.npz
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

RENDER_DISTANCE_M = 3.0
RENDER_COUNT = 4


def images() -> list[np.ndarray]:
    """The photo and the renders (ppacap's environment)."""
    from matplotlib import cbook
    from PIL import Image

    from ppacap.geometry.camera import CameraPreset
    from ppacap.sim.body import body_model
    from ppacap.sim.views import actor_views

    with Image.open(cbook.get_sample_data("grace_hopper.jpg")) as photo:
        found = [np.asarray(photo.convert("RGB"))]
    views = actor_views(CameraPreset.D435.spec(), body_model(), distance_m=RENDER_DISTANCE_M, count=RENDER_COUNT)
    return found + [view.color for view in views]


def landmarks(rgb: np.ndarray) -> np.ndarray:
    """MediaPipe's 33 landmarks (x, y in its pixels, visibility) on one image (mediapipe's environment)."""
    import mediapipe as mp

    with mp.solutions.pose.Pose(static_image_mode=True, model_complexity=1, enable_segmentation=False) as pose:
        result = pose.process(rgb)
    if result.pose_landmarks is None:
        raise SystemExit("mediapipe found no person")
    height, width = rgb.shape[:2]
    return np.array([[p.x * width, p.y * height, p.visibility] for p in result.pose_landmarks.landmark])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    steps = parser.add_subparsers(dest="step", required=True)
    steps.add_parser("images", help="write the images (ppacap's environment)").add_argument("out", type=Path)
    step = steps.add_parser("landmarks", help="run mediapipe on them (its environment)")
    step.add_argument("images", type=Path)
    step.add_argument("out", type=Path)
    args = parser.parse_args()
    if args.step == "images":
        np.savez_compressed(args.out, *images())
        print(f"wrote {args.out}")
    else:
        stored = np.load(args.images)
        found = np.stack([landmarks(stored[name]) for name in stored.files])
        np.savez_compressed(args.out, landmarks=found.astype(np.float32))
        print(f"wrote {args.out}: {found.shape[0]} images, 33 landmarks each")


if __name__ == "__main__":
    main()
