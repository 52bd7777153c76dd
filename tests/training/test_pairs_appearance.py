"""Synthetic pairs with a randomised reference appearance (PairSampler(appearance_prob))."""

from __future__ import annotations

import numpy as np
import pytest

from vipose.datagen.models import builtin_model
from vipose.training.pairs import APPEARANCES, PairSampler

pytestmark = pytest.mark.render

HW = (120, 160)
N = 16


@pytest.fixture(scope="module")
def models():
    return [builtin_model("sugar_box"), builtin_model("tomato_soup_can")]


def _pairs(models, renderer, prob: float, seed: int = 3) -> list:
    sampler = PairSampler(models, out_hw=HW, seed=seed, renderer=renderer, appearance_prob=prob)
    return [sampler.sample() for _ in range(N)]


@pytest.fixture(scope="module")
def plain(models, renderer):
    return _pairs(models, renderer, 0.0)


@pytest.fixture(scope="module")
def mixed(models, renderer):
    return _pairs(models, renderer, 0.6)


def test_default_keeps_every_reference_in_the_mesh_colours(plain):
    assert {p.appearance for p in plain} == {"mesh"}


def test_appearance_changes_the_reference_only(plain, mixed):
    # Same seed: same poses, labels, crops and I_t; only some I^R differ.
    assert {p.appearance for p in mixed} == set(APPEARANCES)  # 16 pairs at 0.6: all three
    for a, b in zip(plain, mixed, strict=True):
        np.testing.assert_array_equal(a.label, b.label)
        np.testing.assert_array_equal(a.T_prev, b.T_prev)
        np.testing.assert_array_equal(a.T_cur, b.T_cur)
        np.testing.assert_array_equal(a.img_t, b.img_t)
        assert a.box == b.box and a.model_index == b.model_index
        assert a.visible_fraction == b.visible_fraction
        # The silhouette is the object's at T_prev whatever its colours.
        sil_a, sil_b = a.img_r.max(axis=2) > 0, b.img_r.max(axis=2) > 0
        assert (sil_a != sil_b).mean() < 0.01
        if b.appearance == "mesh":
            np.testing.assert_array_equal(a.img_r, b.img_r)
        else:
            assert np.abs(a.img_r.astype(int) - b.img_r.astype(int)).mean() > 5


def test_uniform_reference_is_one_colour_within_shading(mixed):
    uniform = [p for p in mixed if p.appearance == "uniform"]
    assert uniform
    for p in uniform:
        px = p.img_r[p.img_r.max(axis=2) > 0].astype(float)
        # one hue: every pixel's chromaticity (rgb / sum) near the mean one
        chroma = px / np.maximum(px.sum(axis=1, keepdims=True), 1.0)
        assert np.abs(chroma - np.median(chroma, axis=0)).max(axis=1).mean() < 0.03


def test_procedural_reference_is_a_pattern_unlike_the_mesh(plain, mixed):
    for a, b in zip(plain, mixed, strict=True):
        if b.appearance == "procedural":
            both = (a.img_r.max(axis=2) > 0) & (b.img_r.max(axis=2) > 0)
            assert b.img_r[both].astype(float).std(axis=0).min() > 8  # a pattern, not flat
            assert np.abs(a.img_r[both].astype(int) - b.img_r[both].astype(int)).mean() > 15


def test_same_seed_same_pairs(models, renderer, mixed):
    again = _pairs(models, renderer, 0.6)
    for a, b in zip(mixed, again, strict=True):
        assert a.appearance == b.appearance
        np.testing.assert_array_equal(a.img_r, b.img_r)
        np.testing.assert_array_equal(a.img_t, b.img_t)
        np.testing.assert_array_equal(a.label, b.label)
    other = _pairs(models, renderer, 0.6, seed=4)
    assert any(not np.array_equal(a.label, b.label) for a, b in zip(mixed, other, strict=True))


def test_variants_are_uploaded_once(models, renderer):
    start = renderer.uploads
    sampler = PairSampler(models, out_hw=HW, seed=9, renderer=renderer, appearance_prob=1.0)
    for _ in range(2 * N):
        sampler.sample()
    # Each render key at most once: tints and light jitter cost no upload.
    assert len(sampler._variants) == 2 * len(models)
    assert renderer.uploads - start <= len(sampler._clutter) + len(sampler._variants)


def test_bad_appearance_prob(models, renderer):
    for bad in (-0.1, 1.5):
        with pytest.raises(ValueError, match="appearance_prob"):
            PairSampler(models, out_hw=HW, renderer=renderer, appearance_prob=bad)


def test_train_cli_option():
    from vipose.training.train_cli import build_parser, sampler_options

    assert build_parser().parse_args(["--out", "x.pt"]).appearance_prob == 0.0
    args = build_parser().parse_args(["--out", "x.pt", "--appearance-prob", "0.3"])
    assert sampler_options("paper", None, args.appearance_prob) == {"appearance_prob": 0.3}
    assert sampler_options("paper", None) == {}  # unchanged commands: unchanged sampler
    with pytest.raises(ValueError, match="--appearance-prob"):
        sampler_options("paper", None, 1.5)
