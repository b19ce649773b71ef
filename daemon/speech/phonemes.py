"""Phoneme → MPEG-4 viseme tables (FAP 1 numbering: 0 neutral/silence, 1–14 the standard visemes).

Five phoneme alphabets are known:

- ``arpabet``: CMUdict / TIMIT ARPAbet (case-insensitive, stress digits allowed: ``AH0``, ``iy``, ``bcl``),
- ``sampa``: SAMPA / X-SAMPA (case-sensitive: ``T`` is "think", ``t`` is "tip"),
- ``espeak``: the phoneme mnemonics espeak-ng reports (``espeak-ng -x``, its phoneme events; voice en),
- ``mrpa``: the CSTR/Festival British alphabet used by MOCHA-TIMIT labels (``ii``, ``@@``, ``sh``),
- ``ipa``: IPA symbols (Montreal Forced Aligner, ``espeak-ng --ipa``).

MPEG-4 has five vowel visemes only (10 A: "car", 11 e "bed", 12 I "tip", 13 Q "top", 14 U "book"); every
other vowel goes to the nearest one by jaw opening and lip rounding: open unrounded vowels (æ, ʌ, a, aɪ, aʊ)
→ 10; mid and central vowels (ɛ, eɪ, ə, ɜː) → 11; close front vowels (iː, ɪə) → 12; rounded open/mid back
vowels (ɒ, ɔː, ɔɪ, oʊ) → 13; close rounded vowels (uː, ʊ, ʊə) → 14. A diphthong takes the viseme of its
first element except where the rounding dominates (``@U``/``əʊ`` → 14). Consonants outside the standard list:
w → 14 (rounded), j → 12, ŋ, x, h and the glottal stop → 5 (back consonants with relaxed lips), ʒ → 6,
syllabic l/n → 8, syllabic m → 1, flaps → 4; stop closures in TIMIT (``bcl`` …) take their stop's viseme.
Unknown phonemes map to 0 (neutral) with one warning per phoneme and mapper.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Iterable, Mapping

log = logging.getLogger(__name__)

N_VISEMES = 15  # 0 neutral + the 14 MPEG-4 visemes

#: FAP 1 viseme number -> (short name, example phonemes)
VISEME_NAMES: tuple[str, ...] = (
    "neutral", "p_b_m", "f_v", "T_D", "t_d", "k_g", "tS_dZ_S", "s_z", "n_l", "r", "A:", "e", "I", "Q", "U",
)
VISEME_EXAMPLES: tuple[str, ...] = (
    "silence", "put, bed, mill", "far, voice", "think, that", "tip, doll", "call, gas", "chair, join, she",
    "sir, zeal", "lot, not", "red", "car", "bed", "tip", "top", "book",
)
BILABIAL = 1
VOWELS = frozenset({10, 11, 12, 13, 14})
OPEN_VOWELS = frozenset({10, 13})
ROUNDED = frozenset({13, 14})

SILENCE = frozenset({"", "_", "__", "_:", "_!", "_^", "||", "|", "#", "sil", "SIL", "sp", "SP", "pau", "PAU",
                     "h#", "H#", "#h", "epi", "EPI", "spn", "SPN", "breath", "<sil>", "<p:>", "silence"})


class PhonemeError(ValueError):
    """An unknown alphabet or a phoneme label that cannot be read."""


def _table(spec: Mapping[int, str]) -> dict[str, int]:
    out: dict[str, int] = {}
    for viseme, names in spec.items():
        for name in names.split():
            out[name] = viseme
    return out


ARPABET = _table({
    1: "B M P EM BCL PCL", 2: "F V", 3: "DH TH", 4: "D T DX TCL DCL", 5: "G K NG HH HV Q GCL KCL",
    6: "CH JH SH ZH", 7: "S Z", 8: "L N EL EN NX", 9: "R", 10: "AA AE AW AY", 11: "AH EH ER EY AX AXR AX-H",
    12: "IH IY IX Y", 13: "AO OW OY", 14: "UH UW UX W WH",
})
SAMPA = _table({
    1: "p b m m=", 2: "f v F", 3: "T D", 4: "t d 4 4_d t_d d_d", 5: "k g N x G ? h h\\ q X R",
    6: "tS dZ S Z ts dz", 7: "s z", 8: "n l n= l= 5 L J", 9: "r r\\ r\\` R\\",
    10: "A: A a a: { aI aU V 6 a_I a_U", 11: "e e: E E: @ @` 3 3: 3` eI e@ E@ @: e_I",
    12: "i i: I i@ I@ 1 j y:", 13: "Q O O: OI o o: oU O@ Oy 9 2", 14: "u u: U U@ @U u@ w y Y 8 }",
})
MRPA = _table({
    1: "p b m", 2: "f v", 3: "th dh", 4: "t d", 5: "k g ng h x", 6: "ch jh sh zh", 7: "s z", 8: "n l",
    9: "r", 10: "a aa uh ai au", 11: "e @ @@ ei e@", 12: "i ii i@ y", 13: "o oo oi", 14: "u uu u@ ou w",
})
#: espeak-ng English phoneme mnemonics (checked against the phoneme events of espeak-ng 1.51, voice en)
ESPEAK = _table({
    1: "p b m m- m=", 2: "f v", 3: "T D", 4: "t d t# d# t2 d2 *", 5: "k g N x ? h h# C k- g-",
    6: "tS dZ S Z S; Z;", 7: "s z s2 z2 z#", 8: "n l L n- l- L2 n2 l/ l/2 @L", 9: "r r- R r/ 3r",
    10: "a A: A a# aI aU A@ aI@ aU@ aa V a2 aI3 aI2", 11: "e E @ @- @2 @5 3 3: eI e@ E2 E3",
    12: "i i: I I2 I# i@ i@3 j IR", 13: "0 O O: O@ o@ OI o oU O2 0#", 14: "u u: U U@ U2 @U u@ w y Y",
})
IPA = _table({
    1: "p b m m̩ ɱ", 2: "f v", 3: "θ ð", 4: "t d ɾ tʰ ʔt", 5: "k g ɡ ŋ h x ʔ ɣ kʰ ç ɦ",
    6: "tʃ dʒ ʃ ʒ t͡ʃ d͡ʒ", 7: "s z", 8: "n l ɫ n̩ l̩ ɫ̩ ɲ ʎ", 9: "r ɹ ɻ ɾʲ ʁ ɹ̩",
    10: "ɑ ɑː a aː æ ʌ aɪ aʊ ɐ", 11: "e eː ɛ ɛː ə ɚ ɜ ɜː ɝ eɪ ɛə eə əː", 12: "i iː ɪ ɪə j ɨ",
    13: "ɒ ɔ ɔː ɔɪ o oː oʊ ɔə", 14: "u uː ʊ ʊə əʊ w y ʏ ʉ ɵ",
})
TABLES: dict[str, dict[str, int]] = {"arpabet": ARPABET, "sampa": SAMPA, "espeak": ESPEAK, "mrpa": MRPA,
                                     "ipa": IPA}
ALPHABETS = ("auto", *TABLES)
_ARPA_STRESS = re.compile(r"^([A-Za-z]+(?:-H)?)([012])?$")
_STRESS = "'ˈˌ,%=;"  # espeak/IPA stress and syllable marks that carry no viseme
_VARIANT = re.compile(r"[0-9#/\-;~]+$")


def _lookup(name: str, alphabet: str) -> int | None:
    """Viseme of one phoneme label in ``alphabet``, or None."""
    if name in SILENCE:
        return 0
    if alphabet == "arpabet":
        m = _ARPA_STRESS.match(name)
        if not m:
            return None
        base = m.group(1).upper()
        if base == "AH" and m.group(2) in ("1", "2"):
            return 10  # stressed AH is the strut vowel (cut): open, not schwa
        return ARPABET.get(base)
    table = TABLES[alphabet]
    if alphabet == "mrpa":
        return table.get(name.lower())
    stripped = name.strip(_STRESS)
    if stripped in table:
        return table[stripped]
    if alphabet in ("espeak", "sampa"):
        shorter = _VARIANT.sub("", stripped)  # espeak variants: I2 -> I, i@3 -> i@, a# -> a, l/ -> l
        if shorter != stripped and shorter in table:
            return table[shorter]
    if alphabet == "ipa":
        plain = "".join(c for c in stripped if c.isalpha() or c == "ː")  # drop diacritics and tie bars
        if plain in table:
            return table[plain]
        if plain.rstrip("ː") in table:
            return table[plain.rstrip("ː")]
    return None


def detect_alphabet(labels: Iterable[str]) -> str:
    """The alphabet that knows most of ``labels`` (ties: arpabet, sampa, espeak, mrpa, ipa)."""
    names = [x for x in set(labels) if x not in SILENCE]
    if not names:
        return "sampa"
    best, best_score = "sampa", -1
    for alphabet in TABLES:
        score = sum(_lookup(x, alphabet) is not None for x in names)
        if score > best_score:
            best, best_score = alphabet, score
    return best


class PhonemeMapper:
    """Maps phoneme labels of one alphabet to viseme numbers; unknown labels → 0 with one warning each.

    ``alphabet`` is one of :data:`ALPHABETS`; ``"auto"`` decides on the first :meth:`map_all` call (or
    per label in :meth:`viseme` until then, trying every table in order).
    """

    def __init__(self, alphabet: str = "auto") -> None:
        if alphabet not in ALPHABETS:
            raise PhonemeError(f"unknown phoneme alphabet {alphabet!r} (expected {', '.join(ALPHABETS)})")
        self.alphabet = alphabet
        self.unknown: dict[str, int] = {}  # label -> how often it was seen

    def viseme(self, phoneme: str) -> int:
        """Viseme number 0..14 of ``phoneme``."""
        name = phoneme.strip()
        alphabets = TABLES if self.alphabet == "auto" else (self.alphabet,)
        for alphabet in alphabets:
            v = _lookup(name, alphabet)
            if v is not None:
                return v
        if name not in self.unknown:
            log.warning("unknown phoneme %r (alphabet %s): shown as the neutral viseme", name, self.alphabet)
            self.unknown[name] = 0
        self.unknown[name] += 1
        return 0

    def map_all(self, phonemes: Iterable[str]) -> list[int]:
        """Viseme numbers of a whole label sequence (fixes the alphabet first when it is ``auto``)."""
        names = [p.strip() for p in phonemes]
        if self.alphabet == "auto":
            self.alphabet = detect_alphabet(names)
            log.info("phoneme labels read as %s", self.alphabet)
        return [self.viseme(p) for p in names]


def viseme_of(phoneme: str, alphabet: str = "auto") -> int:
    """Viseme number of one phoneme (a fresh mapper: warns on every unknown call)."""
    return PhonemeMapper(alphabet).viseme(phoneme)
