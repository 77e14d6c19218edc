"""The run's TensorBoard events, written in this process, and the loop's clock (SPS, the progress line).

TRY NOT TO MODIFY. CleanRL's TensorBoard names and torch's SummaryWriter's method names; no JAX.
"""

import contextlib
import os
import socket
import time
from typing import Optional

import numpy as np
from tensorboard.compat.proto import event_pb2, summary_pb2
from tensorboard.plugins.text import metadata as text_metadata
from tensorboard.summary.writer.record_writer import RecordWriter
from tensorboard.util import tensor_util

from plad_utils import safe_files
from plad_utils.flags import fail


class SummaryWriter:
    """TensorBoard events, written in this process (tensorboard's record format, torch's SummaryWriter's
    method names): a full disk is one line and exit 1, never a writer thread's traceback or a hang."""

    wandb_run = None  # --track: a W&B run that gets every scalar too (start_wandb)

    def __init__(self, log_dir: str, purge_step: Optional[int] = None):
        self.path = os.path.join(log_dir, f"events.out.tfevents.{time.time():.6f}.{socket.gethostname()}.{os.getpid()}")
        try:
            os.makedirs(log_dir, exist_ok=True)
            self._records = RecordWriter(os.fdopen(os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT | os.O_EXCL
                                                           | safe_files.NOFOLLOW, 0o644), "ab"))
        except OSError as e:
            fail(f"the event file {self.path} cannot be written ({e.strerror})")
        self._add(event_pb2.Event(file_version="brain.Event:2"))
        if purge_step is not None:  # resumed: TensorBoard drops the earlier processes' events from this step on
            self._add(event_pb2.Event(step=purge_step, session_log=event_pb2.SessionLog(status=event_pb2.SessionLog.START)))

    def _add(self, event):
        event.wall_time = time.time()
        self._io(self._records.write, event.SerializeToString())

    def _io(self, operation, *data):
        try:
            operation(*data)
        except OSError as e:
            fail(f"the event file {self.path} cannot be written ({e.strerror})")

    def add_scalar(self, tag: str, value: float, step: int):
        summary = summary_pb2.Summary(value=[summary_pb2.Summary.Value(tag=tag, simple_value=float(value))])
        self._add(event_pb2.Event(step=int(step), summary=summary))
        if self.wandb_run is not None:  # --track: the same scalar, against global_step as CleanRL's runs plot it
            self.wandb_run.log({tag: float(value), "global_step": int(step)})

    def add_text(self, tag: str, text: str, step: int = 0):
        value = summary_pb2.Summary.Value(
            tag=tag, metadata=text_metadata.create_summary_metadata(display_name=None, description=None),
            tensor=tensor_util.make_tensor_proto(np.array(text, dtype=object)))
        self._add(event_pb2.Event(step=step, summary=summary_pb2.Summary(value=[value])))

    def flush(self):
        self._io(self._records.flush)

    def close(self):
        if not self._records.closed:
            self._io(self._records.close)


def format_duration(seconds: float) -> str:
    """'1h02m03s' (or '2m03s') for the progress line."""
    m, s = divmod(int(seconds), 60)
    h, m = divmod(m, 60)
    return f"{h}h{m:02d}m{s:02d}s" if h else f"{m}m{s:02d}s"


class Clock:
    """The training loop's speed: charts/SPS over each --log-freq window with the evaluations left out, and the
    progress line's SPS, elapsed time and ETA since the process started (from the step it started or resumed at). The ETA
    is the learning phase's rate over the steps left: the random actions before --learning-starts run many times
    faster, and a rate over them was off by 10x. Durations are read from the monotonic clock: a wall clock set back or
    forward (NTP, a suspended laptop, a VM migrated) had made the SPS negative and the ETA "-1h59m"."""

    def __init__(self, start_step: int, total_timesteps: int, learning_starts: int):
        self.start_step, self.total_timesteps, self.learning_starts = start_step, total_timesteps, learning_starts
        self.start_time = self.window_time = time.monotonic()
        self.window_step = start_step
        self.learning_from = (start_step, self.start_time)  # (step, time) the learning phase's rate is taken from

    def window_sps(self, step: int) -> float:
        """Env steps per second since the last call (or the start), time spent in `paused()` left out."""
        now = time.monotonic()
        sps = (step - self.window_step) / max(now - self.window_time, 1e-9)
        self.window_time, self.window_step = now, step
        return sps

    @contextlib.contextmanager
    def paused(self):
        """What runs inside (an evaluation) is left out of the window's SPS."""
        start = time.monotonic()
        try:
            yield
        finally:
            self.window_time += time.monotonic() - start

    def progress(self, step: int) -> str:
        """The progress line's start: the step, the SPS since the process started, elapsed time and ETA."""
        now = time.monotonic()
        elapsed = max(now - self.start_time, 1e-9)
        if step <= self.learning_starts:  # (the last line before learning starts is where its rate is taken from)
            self.learning_from = (step, now)
            eta = "ETA after learning starts"
        else:
            rate = (step - self.learning_from[0]) / max(now - self.learning_from[1], 1e-9)
            eta = f"ETA {format_duration((self.total_timesteps - step) / rate)}"
        return (f"step {step:>8d}/{self.total_timesteps}  SPS {(step - self.start_step) / elapsed:6.1f}  "
                f"elapsed {format_duration(elapsed)}  {eta}")
