"""Three frames of an episode video side by side (the first, the middle and the last), the
README's picture of `make run`:

    python scripts/video_frames.py runs/make-run-TIME/episode.mp4 -o docs/make_run_frames.png
"""

import argparse

import imageio_ffmpeg
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def read_frames(path: str) -> list[np.ndarray]:
    reader = imageio_ffmpeg.read_frames(path)
    meta = next(reader)
    width, height = meta["size"]
    return [np.frombuffer(f, np.uint8).reshape(height, width, 3) for f in reader]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("video")
    parser.add_argument("-o", "--out", default="frames.png")
    args = parser.parse_args()
    frames = read_frames(args.video)
    picks = [0, len(frames) // 2, len(frames) - 1]
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.2))
    for ax, i in zip(axes, picks, strict=False):
        ax.imshow(frames[i])
        ax.set_title(f"frame {i}", fontsize=9)
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(args.out, dpi=100)


if __name__ == "__main__":
    main()
