"""Audio cue backends: ``start``, ``destination_reached`` (paper sec. 3.4), ``fault``, ``cancelled``,
``turn_the_part`` (the heading band holds the platform at a bend: :class:`~iiwa_comanip.layers.feedback.TurnCue`).

The cues are :class:`iiwa_comanip.layers.feedback.FeedbackEvent` values (a backend also takes
their strings). A backend has two methods::

    backend.play(cue) -> bool   # True if playback was started (never blocks, never raises)
    backend.close()

- :class:`SpeakerAudioBackend` starts a player process (``aplay -q <cue>.wav`` by default) with
  ``subprocess.Popen`` and never waits for it. A cue is skipped while the previous one still
  plays, except ``fault``, which stops it and plays. A missing player logs one warning and
  playback is off from then on. Cue files missing from ``cue_dir`` are generated when the
  backend is made (not in the loop) as short sine-tone WAVs with the stdlib ``wave`` module.
- :class:`RecordingAudioBackend` records ``(t_s, cue)`` (tests, simulation, demo).
"""

from __future__ import annotations

import array
import logging
import math
import shutil
import subprocess
import sys
import tempfile
import time
import wave
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Protocol

from iiwa_comanip.errors import HardwareError
from iiwa_comanip.layers.feedback import FeedbackEvent

log = logging.getLogger(__name__)

Cue = FeedbackEvent
CUES: tuple[str, ...] = tuple(c.value for c in FeedbackEvent)
SAMPLE_RATE_HZ = 22050

#: tone sequences per cue: (frequency [Hz], duration [s]); 0 Hz = silence
TONES: dict[str, tuple[tuple[float, float], ...]] = {
    "start": ((660.0, 0.12), (0.0, 0.04), (880.0, 0.18)),                                   # rising pair
    "destination_reached": ((523.3, 0.12), (659.3, 0.12), (784.0, 0.30)),                   # major arpeggio
    "fault": ((330.0, 0.18), (0.0, 0.06), (330.0, 0.18), (0.0, 0.06), (330.0, 0.18)),        # low triple beep
    "cancelled": ((660.0, 0.14), (440.0, 0.24)),                                            # falling pair
    "turn_the_part": ((587.3, 0.10), (784.0, 0.10), (587.3, 0.10), (784.0, 0.16)),           # alternating pair
}


def _cue_name(cue: FeedbackEvent | str) -> str:
    name = cue.value if isinstance(cue, FeedbackEvent) else str(cue)
    if name not in TONES:
        raise HardwareError(f"audio: unknown cue {name!r}; cues: {', '.join(CUES)}")
    return name


def tone_pcm(tones: Sequence[tuple[float, float]], rate_hz: int = SAMPLE_RATE_HZ, amplitude: float = 0.5,
             fade_s: float = 0.005) -> bytes:
    """16-bit mono little-endian PCM of a tone sequence; each tone fades in and out over ``fade_s``."""
    out = array.array("h")
    nf = max(1, int(fade_s * rate_hz))
    two_pi = 2.0 * math.pi
    for freq, dur in tones:
        n = int(round(dur * rate_hz))
        if freq <= 0:
            out.extend([0] * n)
            continue
        w = two_pi * freq / rate_hz
        out.extend([int(round(32767 * amplitude * min(1.0, i / nf, (n - 1 - i) / nf) * math.sin(w * i)))
                    for i in range(n)])
    if sys.byteorder != "little":
        out.byteswap()
    return out.tobytes()


def write_cue_wav(path: Path, cue: FeedbackEvent | str) -> Path:
    """Write the cue's tones as a WAV file (mono, 16 bit, 22.05 kHz)."""
    pcm = tone_pcm(TONES[_cue_name(cue)])
    with wave.open(str(path), "wb") as w:
        w.setnchannels(1)
        w.setsampwidth(2)
        w.setframerate(SAMPLE_RATE_HZ)
        w.writeframes(pcm)
    return path


def ensure_cue_files(cue_dir: Path) -> dict[str, Path]:
    """``<cue>.wav`` for every cue in ``cue_dir``, generating the missing ones.

    Existing files (e.g. recorded sounds) are kept. If ``cue_dir`` cannot be written, the missing
    cues are generated in a temporary directory instead (logged).
    """
    cue_dir = Path(cue_dir)
    files: dict[str, Path] = {}
    fallback: Path | None = None
    for name in CUES:
        path = cue_dir / f"{name}.wav"
        if not path.is_file():
            try:
                cue_dir.mkdir(parents=True, exist_ok=True)
                write_cue_wav(path, name)
            except OSError as exc:
                if fallback is None:
                    fallback = Path(tempfile.mkdtemp(prefix="iiwa-comanip-cues-"))
                    log.warning("audio: cannot write cue files in %s (%s); using generated tones in %s",
                                cue_dir, exc, fallback)
                path = write_cue_wav(fallback / f"{name}.wav", name)
        files[name] = path
    return files


class AudioBackend(Protocol):
    def play(self, cue: FeedbackEvent | str) -> bool: ...

    def close(self) -> None: ...


class SpeakerAudioBackend:
    """Plays cue files on the robot's speaker through a player command, without waiting.

    ``player`` is the command, the cue file is appended (default: ``aplay -q`` if found, else
    ``paplay``). ``popen`` is ``subprocess.Popen`` (tests inject a fake). Counters: ``played``,
    ``skipped`` (previous still playing), ``failed`` (player missing or could not start).
    """

    def __init__(self, cue_dir: Path | str, player: Sequence[str] | None = None,
                 popen: Callable[..., Any] = subprocess.Popen) -> None:
        self.files = ensure_cue_files(Path(cue_dir))
        if player is None:
            player = ("aplay", "-q") if shutil.which("aplay") else ("paplay",)
        self.player: tuple[str, ...] = tuple(player)
        self._popen = popen
        self._proc: Any = None
        self._disabled = False
        self.played = 0
        self.skipped = 0
        self.failed = 0
        if shutil.which(self.player[0]) is None:
            self._disable(f"player {self.player[0]!r} not found on PATH")

    def _disable(self, why: str) -> None:
        if not self._disabled:
            log.warning("audio: %s; audio cues are off (the cues are still shown on the UI)", why)
        self._disabled = True

    def busy(self) -> bool:
        """A cue is still playing (reaps a finished player)."""
        if self._proc is None:
            return False
        if self._proc.poll() is None:
            return True
        self._proc = None
        return False

    def play(self, cue: FeedbackEvent | str) -> bool:
        try:
            name = _cue_name(cue)
        except HardwareError as exc:
            log.warning("%s", exc)
            self.failed += 1
            return False
        if self._disabled:
            self.failed += 1
            return False
        if self.busy():
            if name != "fault":
                self.skipped += 1
                return False
            self._proc.terminate()          # a fault cue interrupts whatever plays (no wait)
            self._proc = None
        try:
            self._proc = self._popen([*self.player, str(self.files[name])], stdin=subprocess.DEVNULL,
                                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, close_fds=True)
        except OSError as exc:
            self.failed += 1
            self._disable(f"cannot start {self.player[0]!r}: {exc}")
            return False
        self.played += 1
        return True

    def close(self) -> None:
        """Stop a playing cue (waits at most 1 s for the player to exit)."""
        proc, self._proc = self._proc, None
        if proc is not None and proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout=1.0)
            except subprocess.TimeoutExpired:
                proc.kill()


class RecordingAudioBackend:
    """Records ``(t_s, cue name)`` in :attr:`events`; ``clock`` gives ``t_s`` (default ``time.monotonic``)."""

    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        self._clock = clock
        self.events: list[tuple[float, str]] = []

    def play(self, cue: FeedbackEvent | str) -> bool:
        try:
            name = _cue_name(cue)
        except HardwareError as exc:
            log.warning("%s", exc)
            return False
        self.events.append((self._clock(), name))
        return True

    def close(self) -> None:
        pass
