"""The shard validator: what the writer refuses to write and the reader counts as skipped."""

import json

import numpy as np
import pytest

from data_prep import schema


def sample(vertices):
    t, n, _ = vertices.shape
    faces = np.array([[0, 1, 2]], np.int64)
    meta = {"schema_version": 1, "source": "s", "source_id": "s", "clip": "", "start": 0, "reversed": False,
            "fps": 30.0, "T": t, "N": n, "M": 1, "num_chunks": schema.num_chunks(t),
            "caption": "c", "center": [0.0, 0.0, 0.0], "scale": 1.0, "licence": "",
            "synthetic": True, "split": "train", "subset": "DM_4096v_16f_train"}
    return vertices.astype(np.float32), faces, meta


def raw(vertices, faces, meta):
    """Members as a shard holds them, bypassing encode_sample's own validation."""
    return {"__key__": "k", schema.VERTICES_KEY: schema.npy_bytes(vertices),
            schema.FACES_KEY: schema.npy_bytes(faces.astype(np.int32)),
            schema.META_KEY: json.dumps(meta).encode()}


def window(peak):
    v = np.zeros((16, 4, 3), np.float32)
    v[:, 1, 0] = 0.2
    v[:, 2, 1] = -0.3
    v[7, 3, 2] = peak
    return v


@pytest.mark.parametrize("peak", [0.5, -0.5, 0.5 + 0.5 * schema.VERTEX_BOUND_TOLERANCE])
def test_values_in_the_normalised_range_pass(peak):
    schema.validate("w", *sample(window(peak)))
    schema.decode_sample(raw(*sample(window(peak))))
    schema.encode_sample("k", *sample(window(peak)), vertex_dtype="float16")


@pytest.mark.parametrize("peak", [0.51, -0.7, 3.0, 1e6])
def test_finite_but_implausible_values_are_rejected(peak):
    with pytest.raises(schema.SampleError, match=r"outside the normalised range \[-0.5, 0.5\]"):
        schema.validate("w", *sample(window(peak)))
    with pytest.raises(schema.SampleError, match=r"^\?:k: vertex coordinate"):
        schema.decode_sample(raw(*sample(window(peak))))
    with pytest.raises(schema.SampleError):
        schema.encode_sample("k", *sample(window(peak)))


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_values_are_rejected(bad):
    with pytest.raises(schema.SampleError, match="NaN or Inf"):
        schema.validate("w", *sample(window(bad)))


@pytest.mark.parametrize("captions", [["c", "another phrasing"], ["c"]])
def test_a_list_of_phrasings_that_starts_with_the_caption_passes(captions):
    v, f, meta = sample(window(0.3))
    schema.validate("w", v, f, {**meta, "captions": captions})
    assert schema.decode_sample(raw(v, f, {**meta, "captions": captions})).meta["captions"] == captions


@pytest.mark.parametrize("captions", [["other first", "c"], [], "c", ["c", 3]])
def test_bad_phrasings_in_a_shard_are_one_error_naming_the_sample(captions):
    v, f, meta = sample(window(0.3))
    with pytest.raises(schema.SampleError, match=r"^\?:k: meta.json field 'captions' must be a list of strings"):
        schema.decode_sample(raw(v, f, {**meta, "captions": captions}))
