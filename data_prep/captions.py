"""Captions: a sidecar `captions.jsonl` (one JSON object per line) maps a source
and/or clip to a caption; otherwise a caption is made from the clip/file name.

Each line has "caption" (a string) or "captions" (a list of strings: several phrasings of
the same motion, the first is the clip's caption; both given: "caption" first) and at least
one of "source" (source path, its stem, the file name, or the source id) and "clip". Lookup
order for a clip: (source, clip), then source alone, then the caption(s) stored in the file
itself, then clip alone, then the name-based fallback. A clip with more than one phrasing
gets them all in its metadata ("captions"); a generator's training stream draws one per visit.
"""

from __future__ import annotations

import json
import re
from pathlib import Path, PurePosixPath

CAPTIONS_FILE = "captions.jsonl"


def _entry_captions(entry: dict, where: str) -> tuple[str, ...]:
    """The phrasings of one captions.jsonl line, first the clip's caption; () when none."""
    many = entry.get("captions", [])
    if isinstance(many, str) or not isinstance(many, list) or not all(isinstance(c, str) for c in many):
        raise ValueError(f"{where}: \"captions\" must be a list of strings, got {many!r:.80}")
    caps = [str(entry.get("caption", ""))] + many
    return tuple(dict.fromkeys(c.strip() for c in caps if c.strip()))


class CaptionIndex:
    def __init__(self):
        self.by_source_clip: dict[tuple[str, str], tuple[str, ...]] = {}
        self.by_source: dict[str, tuple[str, ...]] = {}
        self.by_clip: dict[str, tuple[str, ...]] = {}
        self.files: list[str] = []

    def load(self, path: str | Path) -> "CaptionIndex":
        path = Path(path)
        self.files.append(str(path))
        for lineno, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
            line = line.strip()
            if not line or line.startswith("#"):
                continue
            try:
                entry = json.loads(line)
            except json.JSONDecodeError as e:
                raise ValueError(f"{path}:{lineno}: not JSON ({e})") from e
            if not isinstance(entry, dict):
                raise ValueError(f"{path}:{lineno}: not a JSON object")
            caption = _entry_captions(entry, f"{path}:{lineno}")
            if not caption:
                continue
            src = entry.get("source", entry.get("source_id"))
            clip = entry.get("clip")
            if src is not None and clip is not None:
                self.by_source_clip[(str(src), str(clip))] = caption
            elif src is not None:
                self.by_source[str(src)] = caption
            elif clip is not None:
                self.by_clip[str(clip)] = caption
        return self

    def lookup(self, source: str, source_id: str, clip: str, embedded: str = "") -> str:
        """The clip's caption (the first of lookup_all)."""
        return self.lookup_all(source, source_id, clip, (embedded,))[0]

    def lookup_all(self, source: str, source_id: str, clip: str, embedded=()) -> tuple[str, ...]:
        """Every phrasing of the clip, first its caption (the module docstring's order);
        ``embedded``: the caption(s) stored in the file (or made with the clip), first its own."""
        names = _source_names(source, source_id)
        for n in names:
            if (n, clip) in self.by_source_clip:
                return self.by_source_clip[(n, clip)]
        for n in names:
            if n in self.by_source:
                return self.by_source[n]
        embedded = tuple(dict.fromkeys(c for c in embedded if c))
        if embedded:
            return embedded
        if clip and clip in self.by_clip:
            return self.by_clip[clip]
        return (caption_from_name(source, clip),)

    def to_json(self) -> dict:
        return {"files": self.files, "entries": len(self.by_source_clip) + len(self.by_source)
                + len(self.by_clip)}


def _source_names(source: str, source_id: str) -> list[str]:
    p = PurePosixPath(source)
    names = [source, str(p.with_suffix("")), p.name, p.stem, source_id]
    return list(dict.fromkeys(n for n in names if n))


def humanize(name: str) -> str:
    """'Robot_Walking' -> 'robot walking', '1_idle' -> 'idle', 'CesiumMan' -> 'cesium man'."""
    name = re.sub(r"([a-z])([A-Z])", r"\1 \2", name)
    words = [w for w in re.split(r"[\s_\-.|:]+", name.lower()) if w and not w.isdigit()]
    return " ".join(words)


def caption_from_name(source: str, clip: str) -> str:
    """Fallback caption from the file stem and clip name."""
    obj = humanize(PurePosixPath(source).stem) or "object"
    action = humanize(clip)
    if not action or action in ("animation", "take", "default", "action", "mixamo com"):
        return f"a {obj} moving"
    if obj.split()[0] in action.split():
        return f"a {action}"
    return f"a {obj}: {action}"
