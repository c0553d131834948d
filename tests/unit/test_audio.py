"""Audio cues: generated WAV files, the non-blocking speaker backend, the recorder."""

from __future__ import annotations

import logging
import wave

from iiwa_comanip.hw.audio import (
    CUES, SAMPLE_RATE_HZ, TONES, RecordingAudioBackend, SpeakerAudioBackend, ensure_cue_files, tone_pcm,
)
from iiwa_comanip.layers.feedback import FeedbackEvent


class FakeProc:
    def __init__(self, argv):
        self.argv = argv
        self.running = True
        self.terminated = False

    def poll(self):
        return None if self.running else 0

    def terminate(self):
        self.terminated = True
        self.running = False

    def wait(self, timeout=None):
        return 0


class FakePopen:
    def __init__(self):
        self.procs: list[FakeProc] = []

    def __call__(self, argv, **kwargs):
        assert kwargs["stdin"] is not None and kwargs["stdout"] is not None  # never inherits the terminal
        p = FakeProc(argv)
        self.procs.append(p)
        return p


def test_cues_are_the_feedback_events():
    assert CUES == ("start", "destination_reached", "fault", "cancelled", "turn_the_part")
    assert set(TONES) == set(CUES)


def test_generated_wavs_have_the_tone_length(tmp_path):
    files = ensure_cue_files(tmp_path / "cues")
    assert sorted(files) == sorted(CUES)
    for name, path in files.items():
        with wave.open(str(path)) as w:
            assert (w.getnchannels(), w.getsampwidth(), w.getframerate()) == (1, 2, SAMPLE_RATE_HZ)
            expected = sum(round(d * SAMPLE_RATE_HZ) for _, d in TONES[name])
            assert w.getnframes() == expected


def test_existing_cue_files_are_kept(tmp_path):
    (tmp_path / "start.wav").write_bytes(b"my own recording")
    files = ensure_cue_files(tmp_path)
    assert files["start"].read_bytes() == b"my own recording"


def test_tone_fades_in_and_out_and_stays_in_range():
    pcm = tone_pcm(((1000.0, 0.1),))
    import array
    a = array.array("h", pcm)
    assert len(a) == round(0.1 * SAMPLE_RATE_HZ)
    assert a[0] == 0 and abs(a[-1]) < 200
    assert 0.45 * 32767 < max(a) <= 0.5 * 32767 + 1


def test_speaker_starts_player_without_waiting_and_skips_while_busy(tmp_path):
    popen = FakePopen()
    sp = SpeakerAudioBackend(tmp_path, player=["true", "-q"], popen=popen)
    assert sp.play(FeedbackEvent.START) is True
    assert popen.procs[0].argv == ["true", "-q", str(tmp_path / "start.wav")]
    assert sp.play("cancelled") is False                       # previous still playing
    assert (sp.played, sp.skipped) == (1, 1)
    popen.procs[0].running = False                             # finished
    assert sp.play(FeedbackEvent.DESTINATION_REACHED) is True
    assert popen.procs[1].argv[-1].endswith("destination_reached.wav")


def test_fault_interrupts_a_playing_cue(tmp_path):
    popen = FakePopen()
    sp = SpeakerAudioBackend(tmp_path, player=["true"], popen=popen)
    sp.play("start")
    assert sp.play("fault") is True
    assert popen.procs[0].terminated and popen.procs[1].argv[-1].endswith("fault.wav")


def test_missing_player_warns_once_and_never_raises(tmp_path, caplog):
    popen = FakePopen()
    with caplog.at_level(logging.WARNING, logger="iiwa_comanip.hw.audio"):
        sp = SpeakerAudioBackend(tmp_path, player=["no-such-player-xyz"], popen=popen)
        for cue in CUES * 3:
            assert sp.play(cue) is False
    assert popen.procs == [] and sp.failed == 3 * len(CUES)
    assert len([r for r in caplog.records if "no-such-player-xyz" in r.getMessage()]) == 1


def test_player_that_cannot_start_disables_audio(tmp_path, caplog):
    def broken_popen(argv, **kwargs):
        raise PermissionError(13, "Permission denied", argv[0])
    with caplog.at_level(logging.WARNING, logger="iiwa_comanip.hw.audio"):
        sp = SpeakerAudioBackend(tmp_path, player=["true"], popen=broken_popen)
        assert sp.play("start") is False
        assert sp.play("fault") is False
    assert sp.failed == 2 and len(caplog.records) == 1


def test_unknown_cue_is_logged_not_raised(tmp_path):
    sp = SpeakerAudioBackend(tmp_path, player=["true"], popen=FakePopen())
    assert sp.play("fanfare") is False


def test_real_player_process_runs_in_the_background(tmp_path):
    # the cue file is appended as $1 and ignored: the "player" plays for 30 s
    sp = SpeakerAudioBackend(tmp_path, player=["sh", "-c", "sleep 30", "player"])
    assert sp.play("start") is True
    assert sp.busy()                                          # still running: play did not wait
    assert sp.play("destination_reached") is False and sp.skipped == 1
    proc = sp._proc
    sp.close()
    assert proc.poll() is not None                            # close stopped it


def test_recorder_records_cue_names_on_the_given_clock():
    t = [1.5]
    rec = RecordingAudioBackend(clock=lambda: t[0])
    rec.play(FeedbackEvent.START)
    t[0] = 9.0
    rec.play("destination_reached")
    assert rec.play("nope") is False
    assert rec.events == [(1.5, "start"), (9.0, "destination_reached")]
