"""The live microphone loop: an audio source feeds :class:`~torchdoa.streaming.StreamingDOA`.

The source (a PortAudio input stream through ``sounddevice``, or a file replayed by a
thread) only copies each block into a bounded queue, so the audio callback never waits
on the DOA computation; the main thread takes blocks from the queue, runs the module
and reports every good frame.
"""
import json
import queue
import sys
import threading
import time
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable, Dict, Optional, TextIO

import numpy as np
import torch

from ..core.streaming import StreamingDOA
from ..io.columns import AZIMUTH, CONFIDENCE, GOOD, ITD, RATIO, TIME

BLOCK_S = 0.01


@dataclass
class ListenStats:
    blocks: int = 0
    samples: int = 0
    frames: int = 0
    good: int = 0
    dropped: int = 0
    status_flags: int = 0


def check_input_device(info: Dict, name) -> None:
    """Raise ``ValueError`` unless a ``sounddevice`` device record has 2 input channels."""
    channels = int(info.get("max_input_channels", 0))
    if channels < 2:
        raise ValueError(f"input device {name!r} ({info.get('name', '?')}) has {channels} input "
                         "channel(s); torchdoa listen needs 2 (left and right ear)")


def _sounddevice():
    try:
        import sounddevice
    except (ImportError, OSError) as exc:
        raise ValueError(f"live input needs sounddevice and the PortAudio library "
                         f"(pip install sounddevice; Debian: apt install libportaudio2): {exc}"
                         ) from exc
    return sounddevice


def find_input_device(device) -> Dict:
    """The ``sounddevice`` record of an input device by name or index (None: default)."""
    sd = _sounddevice()
    try:
        info = sd.query_devices(device, kind="input")
    except (ValueError, sd.PortAudioError) as exc:
        inputs = [d["name"] for d in sd.query_devices() if d["max_input_channels"] > 0]
        raise ValueError(f"no input device {device!r}: {exc}; input devices here: "
                         f"{inputs or 'none'}") from exc
    check_input_device(info, device)
    return info


class BlockQueue:
    """A bounded queue of ``(2, n)`` float32 blocks; a full queue drops and counts."""

    def __init__(self, max_blocks: int = 2000):
        self.queue: queue.Queue[Optional[np.ndarray]] = queue.Queue(max_blocks)
        self.dropped = 0
        self.status_flags = 0

    def put(self, block: Optional[np.ndarray]) -> None:
        try:
            self.queue.put_nowait(block)
        except queue.Full:
            self.dropped += 1

    def callback(self, indata, frames, time_info, status) -> None:
        """``sounddevice`` input callback: copy and return at once."""
        if status:
            self.status_flags += 1
        self.put(np.ascontiguousarray(indata[:, :2].T, dtype=np.float32))


def replay_file(audio: torch.Tensor, sample_rate: int, blocks: BlockQueue,
                stop: threading.Event, realtime: bool = True,
                block_s: float = BLOCK_S) -> threading.Thread:
    """Feed ``(2, time)`` audio to ``blocks`` from a thread, at real-time pace if asked;
    a ``None`` block marks the end."""
    n = max(1, int(round(block_s * sample_rate)))
    data = audio.to(torch.float32).numpy()

    def run():
        t0 = time.monotonic()
        for i in range(0, data.shape[1], n):
            if stop.is_set():
                break
            block = data[:, i:i + n].copy()
            if realtime:
                delay = t0 + (i + n) / sample_rate - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                blocks.put(block)
            else:
                blocks.queue.put(block)  # no real time: wait, drop nothing
        blocks.queue.put(None)

    thread = threading.Thread(target=run, name="torchdoa-replay", daemon=True)
    thread.start()
    return thread


def format_row(row, wall: float, jsonl: bool) -> str:
    """One output line for a good frame (``row`` as in :data:`~torchdoa.streaming.ROW_COLUMNS`)."""
    t, itd, az, ratio, conf = (float(row[c]) for c in (TIME, ITD, AZIMUTH, RATIO, CONFIDENCE))
    stamp = datetime.fromtimestamp(wall, timezone.utc).isoformat(timespec="milliseconds")
    deg = float(np.degrees(az))
    if jsonl:
        return json.dumps({"wall_time": stamp, "unix_time": round(wall, 6), "time_s": round(t, 6),
                           "azimuth_deg": round(deg, 4), "itd_s": itd, "ratio": ratio,
                           "confidence": conf})
    return (f"{stamp}  t {t:9.3f} s  azimuth {deg:+7.2f} deg  ratio {ratio:7.3f}  "
            f"confidence {conf:6.2f}")


def _emit_rows(rows: torch.Tensor, stats: "ListenStats", emit: Callable[[str], None], jsonl: bool) -> None:
    wall = time.time()
    stats.frames += rows.size(0)
    for row in rows[rows[:, GOOD] > 0]:
        stats.good += 1
        emit(format_row(row.tolist(), wall, jsonl))


def run_loop(module: StreamingDOA, blocks: BlockQueue, emit: Callable[[str], None],
             jsonl: bool = False, duration_s: Optional[float] = None) -> ListenStats:
    """Take blocks until the source ends, ``duration_s`` of audio passed, or Ctrl-C."""
    stats = ListenStats()
    limit = None if duration_s is None else int(duration_s * module.sample_rate)
    try:
        while limit is None or stats.samples < limit:
            try:
                block = blocks.queue.get(timeout=0.5)
            except queue.Empty:
                continue
            if block is None:
                break
            rows = module(torch.from_numpy(block))
            stats.blocks += 1
            stats.samples += block.shape[1]
            _emit_rows(rows, stats, emit, jsonl)
    except KeyboardInterrupt:
        pass
    # The frames still waiting for their later stages (stream_stages >= 2).
    _emit_rows(module.flush(), stats, emit, jsonl)
    stats.dropped = blocks.dropped
    stats.status_flags = blocks.status_flags
    return stats


def listen(module: StreamingDOA, device=None, file: Optional[Path] = None,
           realtime: bool = False, jsonl: bool = False, duration_s: Optional[float] = None,
           out: TextIO = sys.stdout, block_s: float = BLOCK_S) -> ListenStats:
    """Run the live loop on a 2-channel input device, or on a file replayed in blocks."""
    def emit(line: str) -> None:
        print(line, file=out, flush=True)

    blocks = BlockQueue()
    module.reset()
    if file is not None:
        from ..io.dataset import read_audio

        audio, _ = read_audio(file, resample_to=module.sample_rate)
        stop = threading.Event()
        thread = replay_file(audio, module.sample_rate, blocks, stop, realtime, block_s)
        try:
            return run_loop(module, blocks, emit, jsonl, duration_s)
        finally:
            stop.set()
            thread.join(timeout=2)
    sd = _sounddevice()
    info = find_input_device(device)
    try:
        stream = sd.InputStream(device=device, channels=2, samplerate=module.sample_rate,
                                blocksize=int(round(block_s * module.sample_rate)),
                                dtype="float32", callback=blocks.callback)
    except sd.PortAudioError as exc:
        raise ValueError(f"cannot open {info['name']!r} for 2 channels at "
                         f"{module.sample_rate} Hz: {exc}") from exc
    stream.start()
    print(f"listening on {info['name']!r} at {module.sample_rate} Hz; Ctrl-C ends",
          file=sys.stderr, flush=True)
    try:
        return run_loop(module, blocks, emit, jsonl, duration_s)
    finally:
        # abort(), not stop(): a source that stopped delivering can hang stop().
        stream.abort()
        stream.close()
