"""``visemespace speak TEXT --model M``: text → espeak-ng speech (WAV) and the matching facial animation.

espeak-ng's library reports each phoneme's position in the audio it generates, so the ``.fap`` frames and
the WAV samples share one clock. The animation starts and ends at the neutral face with a rest before the
first and after the last sound (``animate.REST_PAD``), so the speech is delayed by that lead-in (whole
frames) and the WAV gets the same silence in front and is padded at the end to the ``.fap``'s length; the
``--phonemes`` CSV is on that same clock.
"""

from __future__ import annotations

import argparse
import logging
import sys
import tempfile
from pathlib import Path

from ..errors import UsageError
from .animate import add_output_arguments, render, resolve_expressions, write_animation_preview

log = logging.getLogger(__name__)

HELP = "speak text with espeak-ng: a WAV and the lip-synchronised FAP animation"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("text", help="what to say (use - to read it from stdin)")
    parser.add_argument("--wav", help="write the speech audio (22050 Hz mono 16-bit)")
    parser.add_argument("--voice", default="en", help="espeak-ng voice (default en; see espeak-ng --voices)")
    parser.add_argument("--wpm", type=int, default=175, help="speaking rate, words per minute (80-450)")
    parser.add_argument("--phonemes", help="also write the timed phonemes as CSV start,end,phoneme")
    add_output_arguments(parser)


def run(args: argparse.Namespace) -> int:
    from ...core.model import Model
    from ...speech.animate import lead_in, shifted
    from ...speech.labels import write_csv
    from ...speech.phonemes import PhonemeMapper
    from ...speech.tts import pad_audio, synthesize, write_wav

    text = sys.stdin.read() if args.text == "-" else args.text
    if args.preview:
        from ..preview import check_preview_path

        check_preview_path(args.preview, audio=True)
    model = Model.load(args.model)
    resolve_expressions(model, args.expression)  # bad options fail before anything is written
    if not args.rate > 0:
        raise UsageError(f"--rate must be positive, got {args.rate}")
    speech = synthesize(text, voice=args.voice, wpm=args.wpm)
    mapper = PhonemeMapper("espeak")
    # the neutral lead-in starts before the first sound: delay the speech by whole frames, silence in front
    lead = lead_in(speech.segments, args.rate, mapper)
    segments = shifted(speech.segments, lead)
    if args.phonemes:
        write_csv(segments, args.phonemes)
        print(f"{len(segments)} phonemes -> {args.phonemes}")
    name = Path(args.out).stem if args.out else "speech"
    anim, status = render(args, model, segments, duration=speech.duration + lead, mapper=mapper, name=name,
                          preview=False)
    audio = pad_audio(speech.audio, speech.sample_rate, lead, anim.duration)
    if args.wav:
        write_wav(args.wav, audio, speech.sample_rate)
        print(f"{audio.shape[0] / speech.sample_rate:.3f} s of audio at {speech.sample_rate} Hz "
              f"({lead:.3f} s of silence before the speech) -> {args.wav}")
    if args.preview:
        with tempfile.TemporaryDirectory() as tmp:
            wav = None
            if Path(args.preview).suffix.lower() == ".mp4":  # the sound goes in with the face
                wav = Path(args.wav) if args.wav else write_wav(Path(tmp) / "speech.wav", audio, speech.sample_rate)
            write_animation_preview(args, model, anim, name, wav)
    return status  # 1 when a --publish output was disabled (the files above are whole)
