"""Speech animation: phonemes → MPEG-4 visemes → key-frames in the viseme space → transitions → FAPs.

Modules: :mod:`.phonemes` (tables), :mod:`.labels` (label files), :mod:`.keyframes`, :mod:`.transitions`,
:mod:`.expressions`, :mod:`.animate` (the offline chain and publishing), :mod:`.tts` (espeak-ng),
:mod:`.live` (live phoneme events), :mod:`.compare` (the transition comparison of docs/transitions.md).
User guide: docs/speech.md.
"""
