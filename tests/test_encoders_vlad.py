"""VLAD / PCA / vocabulary functions and the weight-free rootsift-vlad encoder."""

from __future__ import annotations

import numpy as np
import pytest

from epg.encoders.base import create_encoder, encoder_from_saved, l2_normalize
from epg.encoders.rootsift import RootSiftVladEncoder, rootsift
from epg.encoders.vlad import (
    DescriptorMemo,
    fit_pca,
    fit_vocabulary,
    image_digest,
    load_vocabulary,
    sample_descriptors,
    save_vocabulary,
    vlad,
)
from epg.errors import EncoderError


def textured(seed: int, size: tuple[int, int] = (160, 120)) -> np.ndarray:
    """A random smooth-blob RGB image: enough texture for SIFT, distinct per seed."""
    import cv2

    rng = np.random.default_rng(seed)
    small = rng.integers(0, 256, (size[1] // 8, size[0] // 8, 3), dtype=np.uint8)
    big = cv2.resize(small, size, interpolation=cv2.INTER_CUBIC)
    noise = rng.integers(0, 40, big.shape, dtype=np.uint8)
    return np.clip(big.astype(int) + noise, 0, 255).astype(np.uint8)


def test_vlad_properties() -> None:
    rng = np.random.default_rng(0)
    k, d = 8, 16
    centroids = l2_normalize(rng.normal(size=(k, d)))
    x = l2_normalize(centroids[[0, 0, 1, 3]] + 0.1 * rng.normal(size=(4, d)))
    v = vlad(x, centroids)
    assert v.shape == (k * d,) and v.dtype == np.float32
    assert np.linalg.norm(v) == pytest.approx(1.0, abs=1e-5)
    blocks = np.linalg.norm(v.reshape(k, d), axis=1)
    used = {0, 1, 3}
    for c in range(k):
        if c in used:
            assert blocks[c] == pytest.approx(1 / np.sqrt(len(used)), abs=1e-5)
        else:
            assert blocks[c] == 0.0
    assert np.allclose(vlad(np.zeros((0, d)), centroids), 0.0)
    with pytest.raises(EncoderError):
        vlad(np.zeros((3, d + 1)), centroids)


def test_vocabulary_deterministic_and_unit_norm() -> None:
    rng = np.random.default_rng(1)
    per_image = [l2_normalize(rng.normal(size=(500, 12))) for _ in range(6)]
    a = fit_vocabulary(per_image, k=4, seed=3)
    b = fit_vocabulary(iter(per_image), k=4, seed=3)
    assert a.shape == (4, 12)
    assert np.array_equal(a, b)
    assert np.allclose(np.linalg.norm(a, axis=1), 1.0, atol=1e-5)
    with pytest.raises(EncoderError, match="at least 64"):
        fit_vocabulary([per_image[0][:10]], k=64)


def test_sample_descriptors_bounded_and_balanced() -> None:
    rng = np.random.default_rng(2)
    images = [rng.normal(size=(n, 4)) for n in (1000, 1000, 50, 1000)]
    pool = sample_descriptors(iter(images), max_total=800, seed=0)
    assert len(pool) <= 800
    assert len(pool) >= 400


def test_pca_whitened_rank_and_projection() -> None:
    rng = np.random.default_rng(3)
    x = rng.normal(size=(20, 50)) * np.linspace(5, 0.1, 50)
    p = fit_pca(x, dim=512, eps=1e-9)
    assert p.dim == 19
    y = p(x)
    assert np.allclose(y.mean(axis=0), 0.0, atol=1e-4)
    var = y.var(axis=0, ddof=1)
    assert np.allclose(var[:10], 1.0, rtol=0.05)
    regularised = fit_pca(x, dim=512)(x).var(axis=0, ddof=1)
    assert np.all(regularised <= 1.0 + 1e-4) and regularised[0] == pytest.approx(1 / 1.1, rel=0.01)
    q = fit_pca(x, dim=5, whiten=False)
    assert q.dim == 5 and np.allclose(q.scales, 1.0)
    tall = rng.normal(size=(200, 6))
    assert fit_pca(tall, 4).components.shape == (4, 6)
    with pytest.raises(EncoderError, match="pca_dim=0"):
        fit_pca(x[:1], 8)


@pytest.mark.parametrize(("features", "dim"), [(8192, 39), (2048, 128), (300, 7)])
def test_a_rows_projection_does_not_depend_on_its_batch(features: int, dim: int) -> None:
    """A live map encodes its nodes in other batches than `epg build`; the same row must give
    the same float32 (hence fp16) projection alone, in any batch and at any place in it."""
    rng = np.random.default_rng(features)
    p = fit_pca(rng.normal(size=(dim + 20, features)).astype(np.float32), dim)
    x = rng.normal(size=(300, features)).astype(np.float32)
    whole = p(x)
    assert whole.dtype == np.float32 and whole.shape == (300, p.dim)
    for k in range(0, 300, 13):
        np.testing.assert_array_equal(p(x[k:k + 1])[0], whole[k])
        np.testing.assert_array_equal(p(x[k])[None][0], whole[k])
    for a, m in [(3, 5), (17, 100), (250, 50), (1, 299)]:
        np.testing.assert_array_equal(p(x[a:a + m]), whole[a:a + m])
    expected = ((x.astype(np.float64) - p.mean) @ p.components.T.astype(np.float64)) * p.scales
    np.testing.assert_allclose(whole, expected, rtol=1e-5, atol=1e-5)


def test_rootsift_rows_unit_norm() -> None:
    d = rootsift(np.abs(np.random.default_rng(0).normal(size=(5, 128))))
    assert np.allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-5)
    assert np.all(rootsift(np.zeros((2, 128))) == 0)


def fitted_rootsift(images: list[np.ndarray], **options: object) -> RootSiftVladEncoder:
    enc = RootSiftVladEncoder(image_size=(160, 120), clusters=8, **options)
    assert enc.needs_prior_fit and not enc.is_fitted
    enc.fit_prior(images)
    enc.fit_map(enc.map_features(images))
    assert enc.is_fitted
    return enc


def test_rootsift_map_protocol_self_retrieval_and_round_trip() -> None:
    images = [textured(s) for s in range(8)]
    enc = fitted_rootsift(images)
    assert enc.dim == 7
    emb = enc.encode(images)
    assert emb.shape == (8, 7)
    assert np.allclose(np.linalg.norm(emb, axis=1), 1.0, atol=1e-5)
    assert np.array_equal(np.argmax(emb @ emb.T, axis=1), np.arange(8))

    state = {k: v.astype(np.float32) for k, v in enc.state_dict().items()}
    again = encoder_from_saved(enc.describe(), state)
    assert np.array_equal(again.encode(images), emb)
    assert "device" not in enc.config() and "batch_size" not in enc.config()


def test_raw_vlad_and_unfitted_errors() -> None:
    images = [textured(s) for s in range(3)]
    enc = RootSiftVladEncoder(image_size=(160, 120), clusters=8, pca_dim=0)
    with pytest.raises(EncoderError, match="not fitted"):
        enc.encode(images)
    enc.fit_prior(images)
    assert enc.dim == 8 * 128
    emb = enc.encode(images)
    assert emb.shape == (3, 1024)
    assert np.allclose(np.linalg.norm(emb, axis=1), 1.0, atol=1e-5)
    with_pca = RootSiftVladEncoder(image_size=(160, 120), clusters=8)
    with_pca.fit_prior(images)
    with pytest.raises(EncoderError, match="PCA"):
        with_pca.encode(images)


def test_vocabulary_file_round_trip(tmp_path) -> None:
    images = [textured(s) for s in range(3)]
    enc = RootSiftVladEncoder(image_size=(160, 120), clusters=8, pca_dim=0)
    enc.fit_prior(images)
    path = tmp_path / "vocab.safetensors"
    enc.save_vocabulary(path)
    other = RootSiftVladEncoder(image_size=(160, 120), clusters=8, pca_dim=0)
    other.load_vocabulary(path)
    assert not other.needs_prior_fit
    assert np.array_equal(other.encode(images), enc.encode(images))
    centroids, meta = load_vocabulary(path)
    assert centroids.shape == (8, 128) and meta["encoder"] == "rootsift-vlad"

    wrong = RootSiftVladEncoder(image_size=(320, 240), clusters=8, pca_dim=0)
    with pytest.raises(EncoderError, match="fitted for"):
        wrong.load_vocabulary(path)
    bad = tmp_path / "bad.safetensors"
    save_vocabulary(bad, centroids[:4], {"encoder": "rootsift-vlad",
                                         "descriptor": enc.descriptor_config()})
    with pytest.raises(EncoderError, match="8 x 128"):
        RootSiftVladEncoder(image_size=(160, 120), clusters=8).load_vocabulary(bad)
    with pytest.raises(EncoderError, match="not found"):
        load_vocabulary(tmp_path / "missing.safetensors")


def test_unknown_encoder_one_line_error() -> None:
    with pytest.raises(EncoderError) as info:
        create_encoder("no-such-encoder")
    msg = str(info.value)
    assert "unknown encoder 'no-such-encoder'" in msg and "rootsift-vlad" in msg
    assert "\n" not in msg



class TestDescriptorMemo:
    """A vocabulary fit keeps its images' descriptors for the encoding pass that follows."""

    @staticmethod
    def counting(**options: object) -> tuple[RootSiftVladEncoder, list[int]]:
        enc = RootSiftVladEncoder(image_size=(160, 120), clusters=8, batch_size=3, **options)
        computed: list[int] = []
        inner = enc.local_descriptors

        def counted(images: list[np.ndarray]) -> list[np.ndarray]:
            computed.append(len(images))
            return inner(images)

        enc.local_descriptors = counted  # type: ignore[method-assign]
        return enc, computed

    def test_fit_frames_are_not_computed_twice_and_the_features_are_the_same(self) -> None:
        images = [textured(s) for s in range(7)]
        reference = RootSiftVladEncoder(image_size=(160, 120), clusters=8, batch_size=3)
        reference.fit_prior(images[:4])
        reference._fit_memo = None  # everything computed again, as before the memo
        enc, computed = self.counting()
        enc.fit_prior(images[:4])
        assert sum(computed) == 4
        features = enc.map_features(images)
        assert sum(computed) == 7  # only the three frames the fit did not see
        assert computed == [3, 1, 3]  # the fit in batches of 3, then the three missing ones in one
        assert np.array_equal(features, reference.map_features(images))
        assert np.array_equal(enc.fit_map(features), reference.fit_map(reference.map_features(images)))
        assert enc.state_dict().keys() == reference.state_dict().keys()
        enc.map_features(images[:2])
        assert sum(computed) == 9  # handed out once, and forgotten after fit_map

    def test_the_memo_is_bounded_and_keyed_by_pixels(self) -> None:
        memo = DescriptorMemo(max_bytes=100)
        image = textured(0)
        memo.keep(image, np.zeros((5, 4), np.float32))
        memo.keep(textured(1), np.zeros((5, 4), np.float32))  # 80 + 80 bytes: over the bound
        assert len(memo) == 1 and memo.nbytes == 80
        assert memo.take(textured(1)) is None
        assert memo.take(image.copy()) is not None and memo.take(image) is None and memo.nbytes == 0
        assert image_digest(image) != image_digest(image.astype(np.int16))
