"""captions.jsonl: one caption or several phrasings per source / clip, and the refusals."""

import json

import pytest

from data_prep.captions import CaptionIndex
from data_prep.synthetic import CAPTIONS, OBJECT_NAMES, make_clip


def _index(tmp_path, lines) -> CaptionIndex:
    path = tmp_path / "captions.jsonl"
    path.write_text("\n".join(x if isinstance(x, str) else json.dumps(x) for x in lines) + "\n")
    return CaptionIndex().load(path)


def test_several_phrasings_keep_their_order_and_the_caption_comes_first(tmp_path):
    idx = _index(tmp_path, [
        {"source": "fox.glb", "clip": "Run", "caption": "a fox runs", "captions": ["a fox sprints", "a fox runs"]},
        {"source": "fox.glb", "captions": ["a fox moves", " ", "a fox stirs"]},
        {"clip": "Idle", "caption": "standing still"},
    ])
    assert idx.lookup_all("fox.glb", "fox", "Run") == ("a fox runs", "a fox sprints")  # no repeat
    assert idx.lookup("fox.glb", "fox", "Run") == "a fox runs"
    assert idx.lookup_all("animals/fox.glb", "fox", "Walk") == ("a fox moves", "a fox stirs")
    # a file's own phrasings come before the clip-name entry and the fallback
    assert idx.lookup_all("cat.glb", "cat", "Idle", ("a cat naps", "a cat dozes")) == ("a cat naps", "a cat dozes")
    assert idx.lookup_all("cat.glb", "cat", "Idle") == ("standing still",)
    assert idx.lookup_all("cat.glb", "cat", "Jump") == ("a cat: jump",)


@pytest.mark.parametrize("line, problem", [
    ({"source": "a", "captions": "one string"}, '"captions" must be a list of strings'),
    ({"source": "a", "captions": ["ok", 3]}, '"captions" must be a list of strings'),
    ('["not", "an", "object"]', "not a JSON object"),
    ("{broken", "not JSON"),
])
def test_a_bad_line_is_refused_naming_file_and_line(tmp_path, line, problem):
    with pytest.raises(ValueError, match=problem) as e:
        _index(tmp_path, [{"source": "b", "caption": "fine"}, line])
    assert f"{tmp_path / 'captions.jsonl'}:2" in str(e.value)


def test_a_procedural_clip_carries_every_phrasing_of_its_word():
    clip = make_clip(0, 5)
    word = clip.clip.split("_", 1)[1]
    obj = next(o for names in OBJECT_NAMES.values() for o in names
               if clip.caption in {t.format(obj=o) for t in CAPTIONS[word]})
    assert clip.caption not in clip.captions
    assert {clip.caption, *clip.captions} == {t.format(obj=obj) for t in CAPTIONS[word]}
