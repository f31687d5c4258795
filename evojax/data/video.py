"""PyAV video access for LeRobot datasets (no pyarrow needed): keyframe-seeking single-frame
decoding, probing and encoding.

`FrameDecoder.decode(path, t)` seeks to the keyframe at or before t (not the file start), feeds
packets to the decoder until the packet shown at t, drains the decoder's delay, and returns that
frame as RGB uint8; works with B-frames (display order != decode order) and any codec PyAV decodes
(H.264, AV1, ...).
"""

from __future__ import annotations

import math
from collections import OrderedDict
from fractions import Fraction
from pathlib import Path

import numpy as np

try:
    import av
except ImportError:  # mp4 features need PyAV; datasets with parquet images do not
    av = None


def _require_av():
    if av is None:
        raise ImportError("PyAV is needed for mp4 video features: pip install av")
    return av


class DataError(ValueError):
    """Bad dataset content; the message names file, episode and field."""

    def __init__(self, path, episode, field_name, problem):
        self.path, self.episode, self.field = str(path), episode, field_name
        self.problem = str(problem)
        super().__init__(f"{path}: episode {episode}: field {field_name!r}: {problem}")

    def __reduce__(self):  # rebuilt from its parts: a loader worker sends it to the main process
        return type(self), (self.path, self.episode, self.field, self.problem)


class FrameDecoder:
    """PyAV single-frame decoding with an LRU of open containers (one per worker process).

    `decode(path, t)` seeks to the keyframe at or before t, decodes forward up to the packet shown
    at t (then drains the decoder's delay) and returns the first frame whose time
    is >= t - tolerance_s, which must lie within tolerance_s of t.
    Not thread-safe: use one per thread.
    """

    def __init__(self, max_open: int = 16, tolerance_s: float = 1e-4):
        self.max_open, self.tolerance_s = int(max_open), float(tolerance_s)
        self._open: OrderedDict[str, av.container.InputContainer] = OrderedDict()
        self.frames_decoded = 0  # frames decoded so far (seek efficiency)

    def __getstate__(self):
        return {"max_open": self.max_open, "tolerance_s": self.tolerance_s}

    def __setstate__(self, state):
        self.__init__(**state)

    def close(self) -> None:
        while self._open:
            self._open.popitem(last=False)[1].close()

    def _container(self, path: str, episode, name):
        c = self._open.get(path)
        if c is not None:
            self._open.move_to_end(path)
            return c
        _require_av()
        try:
            c = av.open(path)
        except FileNotFoundError:
            raise DataError(path, episode, name, "video file not found") from None
        except (av.error.FFmpegError, OSError) as err:
            raise DataError(path, episode, name, f"corrupt or truncated video ({err})") from None
        if not c.streams.video:
            c.close()
            raise DataError(path, episode, name, "no video stream")
        self._open[path] = c
        while len(self._open) > self.max_open:
            self._open.popitem(last=False)[1].close()
        return c

    def decode(self, path: str | Path, t: float, episode="-", name="video") -> np.ndarray:
        """uint8 (H, W, 3) RGB frame shown at time t (seconds) of `path`."""
        path = str(path)
        c = self._container(path, episode, name)
        stream = c.streams.video[0]
        tb = float(stream.time_base)
        tol = self.tolerance_s
        seek_s = t
        cc = stream.codec_context
        try:
            for _ in range(4):
                c.seek(
                    max(int(math.floor(seek_s / tb)), 0),
                    stream=stream,
                    backward=True,
                    any_frame=False,
                )
                first, got, drained = None, None, False
                for packet in c.demux(stream):
                    last = packet.pts is not None and abs(packet.pts * tb - t) <= tol
                    frames = (
                        list(cc.decode(packet)) if packet.size or packet.pts is not None else []
                    )
                    if (
                        last or packet.size == 0
                    ):  # the target's packet (or EOF): drain the decoder's delay
                        frames += list(cc.decode(None))
                        drained = True
                    for frame in frames:
                        self.frames_decoded += 1
                        ft = frame.pts * tb if frame.pts is not None else frame.time
                        first = ft if first is None else first
                        if got is None and ft >= t - tol:
                            got = frame
                    if got is not None or drained:
                        break
                if got is not None:
                    gt = got.pts * tb if got.pts is not None else got.time
                    if gt <= t + tol:
                        return got.to_ndarray(format="rgb24")
                    if first is not None and first > t - tol and seek_s > 0:
                        # landed past t: seek earlier
                        seek_s = max(seek_s - 1.0, 0.0) if seek_s > 1.0 else 0.0
                        continue
                break
        except (av.error.FFmpegError, OSError) as err:
            self._open.pop(path, None)
            c.close()
            raise DataError(
                path, episode, name, f"decoding failed near t={t:.4f}s ({err})"
            ) from None
        raise DataError(
            path, episode, name, f"no frame within {tol}s of t={t:.4f}s (truncated video?)"
        )


def probe_video(path: Path, episode, name) -> float:
    """Duration in seconds of an mp4's first video stream; unreadable -> DataError."""
    _require_av()
    try:
        with av.open(str(path)) as c:
            if not c.streams.video:
                raise DataError(path, episode, name, "no video stream")
            s = c.streams.video[0]
            if s.duration is not None:
                return float(s.duration * s.time_base)
            return float(c.duration) / 1e6 if c.duration is not None else math.inf
    except FileNotFoundError:
        raise DataError(path, episode, name, "video file not found") from None
    except (av.error.FFmpegError, OSError) as err:
        raise DataError(path, episode, name, f"corrupt or truncated video ({err})") from None


def encode_video(
    path: Path,
    frames: np.ndarray,
    fps: int,
    *,
    codec: str = "libx264",
    gop: int = 2,
    crf: int = 18,
    bframes: int = 0,
) -> None:
    """Encode uint8 frames (T, H, W, 3) RGB to an mp4 at `fps`; frame k gets pts k (time k/fps).

    gop = keyframe interval (LeRobot encodes with g=2); bframes applies to libx264.
    """
    _require_av()
    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as out:
        stream = out.add_stream(codec, rate=fps)
        stream.width, stream.height = int(frames.shape[2]), int(frames.shape[1])
        stream.pix_fmt = "yuv420p"
        stream.time_base = Fraction(1, fps)
        stream.options = {"g": str(gop), "crf": str(crf)} if codec != "mpeg4" else {"g": str(gop)}
        if codec == "libx264":
            stream.options = {**stream.options, "bframes": str(bframes), "preset": "veryfast"}
        for k, img in enumerate(frames):
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")
            frame.pts = k
            for packet in stream.encode(frame):
                out.mux(packet)
        for packet in stream.encode():
            out.mux(packet)
