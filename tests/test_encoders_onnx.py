"""ONNX Runtime against torch, the reference, for the offline encoders: the same embeddings
(cosine >= 0.9999 per vector) on real frames (7-Scenes RedKitchen) and texts; each backend is
recorded in the description and repeats itself bit for bit."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("onnxruntime")
pytest.importorskip("torch")

from epg.data.frame import read_rgb
from epg.encoders import effnet
from epg.encoders.base import Encoder, create_encoder, encoder_from_saved
from epg.encoders.conse import ConseEncoder, load_tokenizer, sentence_onnx
from epg.encoders.device import to_array
from epg.encoders.runtime import prepared_model, run_onnx

pytestmark = [pytest.mark.realdata, pytest.mark.usefixtures("no_network")]
if not ConseEncoder.weights_available():
    pytest.skip("the offline encoders' weights are not installed", allow_module_level=True)

FRAMES = (0, 150, 300, 450, 600, 750, 900, 999)
TEXTS = ["a dining table", "a kettle", "the kitchen sink", "a red chair next to the window", "",
         "x" * 3000, "Zürich café ☕", "a photo of a great white shark"]
MIN_COSINE = 0.9999


def cosines(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.sum(a * b, axis=1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))


@pytest.fixture(scope="module")
def frames(redkitchen: Path) -> list[np.ndarray]:
    return [read_rgb(redkitchen / f"frame-{i:06d}.color.jpg") for i in FRAMES]


def pair(name: str, **settings: object) -> tuple[Encoder, Encoder]:
    return (create_encoder(name, backend="onnx", **settings),
            create_encoder(name, backend="torch", device="cpu", **settings))


class TestConseAgreement:
    def test_texts(self) -> None:
        onnx, ref = pair("conse")
        c = cosines(onnx.encode_text(TEXTS), ref.encode_text(TEXTS))
        assert c.min() >= MIN_COSINE, c

    def test_real_frames(self, frames: list[np.ndarray]) -> None:
        onnx, ref = pair("conse")
        c = cosines(onnx.encode(frames), ref.encode(frames))
        assert c.min() >= MIN_COSINE, c
        p = cosines(onnx.class_probabilities(frames), ref.class_probabilities(frames))
        assert p.min() >= MIN_COSINE, p

    def test_backend_recorded_and_repeatable(self, frames: list[np.ndarray]) -> None:
        onnx, ref = pair("conse")
        assert onnx.describe()["backend"] == "onnx" and ref.describe()["backend"] == "torch"
        assert np.array_equal(onnx.encode(frames[:3]), onnx.encode(frames[:3]))
        again = encoder_from_saved(onnx.describe(), {}, backend="onnx")
        assert np.array_equal(again.encode_text(TEXTS[:3]), onnx.encode_text(TEXTS[:3]))


class TestEffnetVladAgreement:
    def test_local_descriptors(self, frames: list[np.ndarray]) -> None:
        onnx, ref = pair("effnet-vlad")
        for a, b in zip(onnx.local_descriptors(frames), ref.local_descriptors(frames)):
            assert a.shape == b.shape == (80, 320)
            assert cosines(a, b).min() >= MIN_COSINE

    def test_final_embeddings(self, frames: list[np.ndarray]) -> None:
        """Same vocabulary and PCA (fitted with torch), final embeddings from each backend."""
        onnx, ref = pair("effnet-vlad", clusters=8)
        ref.fit_prior(frames)
        ref.fit_map(ref.map_features(frames))
        onnx.load_state_dict(ref.state_dict())
        c = cosines(onnx.encode(frames), ref.encode(frames))
        assert c.min() >= MIN_COSINE, c
        assert np.array_equal(onnx.encode(frames[:2]), onnx.encode(frames[:2]))


class TestPreparedGraphs:
    """What a session loads (the export optimised once, weights in a file beside it) gives the
    export's own outputs bit for bit: maps stay byte-identical within the onnx backend."""

    @staticmethod
    def export_outputs(path: Path, feed: dict[str, np.ndarray]) -> np.ndarray:
        import onnxruntime as ort

        session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        return np.asarray(session.run(None, feed)[0])

    def test_effnet_descriptors(self, frames: list[np.ndarray]) -> None:
        path = effnet.descriptors_onnx(15, 320, 240)
        feed = {"images": to_array(frames[:3], 320, 240, effnet.MEAN, effnet.STD)}
        assert np.array_equal(run_onnx(path, feed), self.export_outputs(path, feed))
        prepared = prepared_model(path)
        assert prepared != path and prepared.with_name(prepared.name + ".data").is_file()

    def test_minilm_sentences(self) -> None:
        path = sentence_onnx()
        tokens = load_tokenizer().encode_batch(TEXTS[:4])
        feed = {name: np.array([getattr(t, field) for t in tokens], dtype=np.int64)
                for name, field in (("input_ids", "ids"), ("attention_mask", "attention_mask"),
                                    ("token_type_ids", "type_ids"))}
        assert np.array_equal(run_onnx(path, feed), self.export_outputs(path, feed))
