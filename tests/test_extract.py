"""Questions as people ask them: the rule-based extractor, the "not English" answer, and the CLI
mistakes that used to do the wrong thing silently (a file name as a text query, a mistyped flag)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from fakes import WordEncoder
from test_fuzz_cli import leaf_parsers
from test_tasks import make_map, search_of

from epg.cli.main import main, make_parser, unrecognized_message
from epg.cli.search_args import check_text_argument
from epg.encoders.base import l2_normalize
from epg.errors import EpgError
from epg.graph.storage import save_map
from epg.tasks.disambiguate import disambiguate
from epg.tasks.extract import NEEDS, extract_query, unreadable_reason
from epg.tasks.query import MapSearch

PHRASINGS = [
    ("Where is my red backpack?", "red backpack"),
    ("Where's the sink?", "sink"),
    ("Where are my keys?", "keys"),
    ("Where\u2019s the nearest toilet?", "toilet"),
    ("Where is the fire extinguisher located?", "fire extinguisher"),
    ("Where are the cups kept?", "cups"),
    ("Where did I leave my phone?", "phone"),
    ("Where did I put the remote?", "remote"),
    ("Where have I left my glasses?", "glasses"),
    ("Do you know where I left my keys?", "keys"),
    ("Where can I find a chair?", "chair"),
    ("Where would I find a towel?", "towel"),
    ("Where can I get a coffee?", "coffee"),
    ("Where can I find a place to relax?", "place to relax"),
    ("Where can I find a place to sit?", "chair"),
    ("Where can I sit down?", "chair"),
    ("Where could I sit?", "chair"),
    ("Where do I sit?", "chair"),
    ("Where can we eat?", "place to eat"),
    ("Where can I sleep?", "bed"),
    ("Where can I lie down?", "bed"),
    ("Where can I wash my hands?", "place to wash hands"),
    ("Where can I sit and read?", "place to sit and read"),
    ("Where should I put my coat?", "place to put coat"),
    ("Can I sit somewhere?", "chair"),
    ("Where do you keep the mugs?", "mugs"),
    ("Where do you keep your towels?", "towels"),
    ("Is there a trip hazard?", "trip hazard"),
    ("Is there any milk?", "milk"),
    ("Is there a bathroom here?", "bathroom"),
    ("Are there any plants in the house?", "plants"),
    ("Is there somewhere to sit?", "chair"),
    ("Is there anywhere I can charge my phone?", "place to charge phone"),
    ("Is there a place to park my bike?", "place to park bike"),
    ("Find a remote control.", "remote control"),
    ("Find me a chair", "chair"),
    ("Find me somewhere to sit", "chair"),
    ("Please find the remote control.", "remote control"),
    ("Can you find me a blanket?", "blanket"),
    ("Take me somewhere to eat", "place to eat"),
    ("Take me somewhere quiet", "quiet place"),
    ("Take me to the kitchen sink, please", "kitchen sink"),
    ("Bring me to the front door", "front door"),
    ("Show me the way to the garage", "garage"),
    ("Go to the sofa", "sofa"),
    ("Let's go to the kitchen", "kitchen"),
    ("Navigate to the printer", "printer"),
    ("How do I get to the bedroom?", "bedroom"),
    ("What's the way to the exit?", "exit"),
    ("I need a pen", "pen"),
    ("I need to sit down", "chair"),
    ("I need somewhere to work", "place to work"),
    ("I need to find my wallet", "wallet"),
    ("I want to sit down for a bit", "chair"),
    ("I'd like to wash my hands", "place to wash hands"),
    ("I'm looking for the stairs", "stairs"),
    ("I am searching for a trash can", "trash can"),
    ("Show me the bookshelf", "bookshelf"),
    ("Show me where the plates are", "plates"),
    ("Could you show me the cat picture?", "cat picture"),
    ("Could you tell me where the toilet is?", "toilet"),
    ("Do we have a microwave?", "microwave"),
    ("Have you seen my glasses?", "glasses"),
    ("Have you seen the dog anywhere?", "dog"),
    ("Which room is the piano in?", "piano"),
    ("Which room has the fridge?", "fridge"),
    ("Locate the exit", "exit"),
    ("Hey robot, where is the sink?", "sink"),
    ("Somewhere to sit, please", "chair"),
    ("I'm hungry", "food"),
    ("I am so thirsty", "drink"),
    ("We're tired", "bed"),
    ("sofa", "sofa"),
    ("a red backpack", "red backpack"),
]
"""How people ask, and the phrase the semantic encoder is given."""

NOT_ENGLISH = [
    ("Wo ist die Küche?", "German"),
    ("¿Dónde está el baño?", "Spanish"),
    ("Où est la cuisine ?", "French"),
    ("Dov'è il bagno?", "Italian"),
    ("Onde está o banheiro?", "Portuguese"),
    ("Waar is mijn sleutel?", "Dutch"),
    ("我的红色背包在哪里？", "Chinese or Japanese letters"),
    ("Где мой рюкзак?", "Cyrillic letters"),
    ("أين المطبخ؟", "Arabic letters"),
    ("Where is the 背包?", "Chinese or Japanese letters"),
]


class TestExtractQuery:
    @pytest.mark.parametrize(("sentence", "expected"), PHRASINGS, ids=[s for s, _ in PHRASINGS])
    def test_phrasings(self, sentence: str, expected: str) -> None:
        assert extract_query(sentence) == expected

    def test_the_table_covers_the_common_forms(self) -> None:
        assert len(PHRASINGS) >= 40
        starts = {" ".join(s.lower().replace("'", " ").split()[:2]) for s, _ in PHRASINGS}
        assert {"where can", "is there", "find me", "take me", "i need", "show me", "where do"} <= starts

    def test_needs_name_a_thing(self) -> None:
        for state, thing in NEEDS.items():
            assert extract_query(f"I'm {state}") == thing
            assert extract_query(f"I feel really {state}.") == thing

    def test_no_rule_keeps_the_words(self) -> None:
        assert extract_query("  Where?  ") == "where"
        assert extract_query("!!!") == "!!!"
        assert extract_query("wo ist die Küche?") == "wo ist die küche"


class TestUnreadable:
    @pytest.mark.parametrize(("sentence", "named"), NOT_ENGLISH)
    def test_other_languages_and_scripts(self, sentence: str, named: str) -> None:
        for text in (sentence, extract_query(sentence)):
            reason = unreadable_reason(text)
            assert reason is not None and named in reason and "reads English only" in reason
            assert "\n" not in reason

    @pytest.mark.parametrize("sentence", [s for s, _ in PHRASINGS] + [
        "Where is the crème brûlée?", "Find the pain au chocolat", "Where is the café?",
        "Take me to the Los Angeles poster", "Where is the bin?", "naïve art print", "Küche",
        "the 5 μm filter", "Where is the dove?", "12 34"])
    def test_english_reads(self, sentence: str) -> None:
        assert unreadable_reason(sentence) is None
        assert unreadable_reason(extract_query(sentence)) is None


class MultilingualWords(WordEncoder):
    reads_english_only = False


class TestNotEnglishIsNotFound:
    def kitchen(self) -> MapSearch:
        return search_of(make_map([[0, 0, 1], [5, 0, 1]], [[0, 5, 1], [5, 5, 1]], ["sink", "sofa"]))

    def test_text_answer(self) -> None:
        search = self.kitchen()
        answer = search.answer("dónde está el sink")
        assert not answer.found and answer.hits == [] and answer.best_relevance == 0.0
        assert "Spanish" in (answer.reason or "") and "English only" in answer.not_found_message()
        assert answer.to_json()["reason"] == answer.reason and answer.to_json()["found"] is False
        english = search.answer("the sink")
        assert english.found and english.reason is None and "reason" not in english.to_json()

    def test_ask_answer(self) -> None:
        result = disambiguate(self.kitchen(), extract_query("Где раковина?"))
        assert not result.found and result.groups == [] and not result.ambiguous
        assert "Cyrillic" in result.to_json()["reason"] and "English only" in result.not_found_message()
        assert "reason" not in disambiguate(self.kitchen(), "sink").to_json()

    def test_a_multilingual_encoder_searches(self) -> None:
        graph = make_map([[0, 0, 1], [5, 0, 1]], [[0, 5, 1], [5, 5, 1]], ["sink", "sofa"])
        search = MapSearch(graph, encoders={"semantic": MultilingualWords()})
        assert search.unreadable("wo ist der sink") is None
        assert search.answer("wo ist der sink").hits[0].node == 0


@pytest.fixture(scope="module")
def conse_map(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A map described as built with ConSE (random embeddings: only the answers that search
    nothing are checked on it, so no weights are loaded)."""
    from epg.encoders.conse import ConseEncoder

    graph = make_map([[0, 0, 1], [5, 0, 1], [10, 0, 1]], [[0, 5, 1], [5, 5, 1], [10, 5, 1]],
                     ["sink", "sofa", "cat"])
    encoder = ConseEncoder(device="cpu")
    rng = np.random.default_rng(0)
    vectors = l2_normalize(rng.normal(size=(len(graph), encoder.dim)))
    graph.embeddings = {"semantic": vectors.astype(np.float16)}
    graph.encoders = {"semantic": encoder.describe()}
    out = tmp_path_factory.mktemp("conse") / "kitchen.epg"
    save_map(graph, out)
    return out


def run_main(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    """(exit status, stdout, stderr) of `epg ARGV` in this process (usage errors included)."""
    try:
        rc = main(list(argv))
    except SystemExit as exc:
        rc = int(exc.code or 0)
    out = capsys.readouterr()
    return rc, out.out, out.err


def one_error_line(err: str, *needles: str) -> str:
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and ": error: " in lines[0] and "Traceback" not in err, err
    for needle in needles:
        assert needle in lines[0], lines[0]
    return lines[0]


class TestNotEnglishCommands:
    def test_ask(self, conse_map: Path, capsys: pytest.CaptureFixture[str]) -> None:
        rc, out, _ = run_main(capsys, "ask", str(conse_map), "¿Dónde está el baño?")
        assert rc == 0 and "Spanish" in out and "the semantic encoder reads English only" in out
        rc, out, _ = run_main(capsys, "ask", str(conse_map), "Wo ist die Küche?", "--json")
        answer = json.loads(out)
        assert rc == 0 and answer["found"] is False and answer["groups"] == []
        assert "German" in answer["reason"] and answer["sentence"] == "Wo ist die Küche?"

    def test_query(self, conse_map: Path, capsys: pytest.CaptureFixture[str]) -> None:
        rc, out, _ = run_main(capsys, "query", str(conse_map), "Где мой рюкзак?", "--json")
        answer = json.loads(out)
        assert rc == 0 and answer["found"] is False and answer["results"] == []
        assert "Cyrillic" in answer["reason"] and "English only" in answer["reason"]
        rc, out, _ = run_main(capsys, "query", str(conse_map), "où est la cuisine")
        assert rc == 0 and out.count("\n") == 1 and "French" in out and "English only" in out

    def test_query_several_maps(self, conse_map: Path, capsys: pytest.CaptureFixture[str]) -> None:
        twin = conse_map.with_name("twin.epg")
        twin.write_bytes(conse_map.read_bytes())
        rc, out, _ = run_main(capsys, "query", str(conse_map), str(twin), "dov'è il bagno", "--json")
        answer = json.loads(out)
        assert rc == 0 and answer["found"] is False and "Italian" in answer["reason"]


class TestTextThatNamesAFile:
    @pytest.fixture
    def frame(self, tmp_path: Path) -> Path:
        path = tmp_path / "frame.jpg"
        cv2.imwrite(str(path), np.zeros((24, 32, 3), np.uint8))
        return path

    def test_an_image_file_is_refused(self, conse_map: Path, frame: Path,
                                      capsys: pytest.CaptureFixture[str]) -> None:
        rc, out, err = run_main(capsys, "query", str(conse_map), str(frame))
        assert rc == 2 and out == ""
        one_error_line(err, "epg query: error:", str(frame), "image file", "--image")

    def test_a_missing_image_name_is_refused(self, conse_map: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
        rc, out, err = run_main(capsys, "query", str(conse_map), "IMG_0042.PNG", "--json")
        assert rc == 2 and out == ""
        one_error_line(err, "IMG_0042.PNG", "no such file", "--image")

    def test_a_second_map_is_not_a_text(self, conse_map: Path, capsys: pytest.CaptureFixture[str]) -> None:
        rc, _, err = run_main(capsys, "query", str(conse_map), str(conse_map))
        assert rc == 2
        one_error_line(err, "is a map file", "after the maps")

    def test_ask_refuses_an_image(self, conse_map: Path, frame: Path,
                                  capsys: pytest.CaptureFixture[str]) -> None:
        rc, _, err = run_main(capsys, "ask", str(conse_map), str(frame))
        assert rc == 2
        one_error_line(err, "epg ask: error:", "not a question", "--image")

    def test_the_image_flag_still_works(self, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
        from test_cli_build import TOY, write_folder_dataset

        data = write_folder_dataset(tmp_path / "d", n=40)
        out = tmp_path / "m.epg"
        assert main(["build", str(data), "-o", str(out), "--quiet", *TOY]) == 0
        capsys.readouterr()
        image = data / "images" / "00003.png"
        rc, _, err = run_main(capsys, "query", str(out), str(image))
        assert rc == 2
        one_error_line(err, "--image PATH")
        rc, stdout, _ = run_main(capsys, "query", str(out), "--image", str(image), "-k", "1", "--json")
        assert rc == 0 and json.loads(stdout)["kind"] == "image"

    def test_words_are_words(self, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
        monkeypatch.chdir(tmp_path)
        (tmp_path / "sink").write_bytes(b"")
        for text in ("sink", "a photo.jpg of the cat", "kitchen sink", "e.g. the sofa", "3.5"):
            check_text_argument(text)
        (tmp_path / "photos").mkdir()
        (tmp_path / "photos" / "IMG_01").write_bytes(b"")
        with pytest.raises(EpgError, match="is a file"):
            check_text_argument(str(Path("photos") / "IMG_01"))


class TestMistypedFlags:
    @pytest.mark.parametrize(("argv", "meant"), [
        (["query", "MAP", "cat", "--k", "5"], "-k"),
        (["query", "MAP", "cat", "--jsn"], "--json"),
        (["ask", "MAP", "where is the cat", "--jsno"], "--json"),
        (["locate", "MAP", "--image", "IMG", "--k", "3"], "-k"),
        (["build", "DATA", "-o", "OUT", "--qiet"], "--quiet"),
        (["info", "MAP", "--nods"], "--nodes"),
        (["query", "MAP", "cat", "--index=exact", "--save-gird=x.jpg"], "--save-grid"),
        (["query", "MAP", "cat", "-json"], "--json"),
    ])
    def test_the_closest_flag_of_the_command(self, argv: list[str], meant: str, conse_map: Path,
                                             tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
        image = tmp_path / "q.png"
        cv2.imwrite(str(image), np.zeros((24, 32, 3), np.uint8))
        paths = {"MAP": str(conse_map), "IMG": str(image), "DATA": str(tmp_path),
                 "OUT": str(tmp_path / "o.epg")}
        rc, out, err = run_main(capsys, *[paths.get(a, a) for a in argv])
        assert rc == 2 and out == ""
        one_error_line(err, f"epg {argv[0]}: error: unrecognized flag", f"(did you mean {meant}?)")

    def test_every_command_suggests_its_own_flags(self) -> None:
        checked = 0
        for path, parser in leaf_parsers(make_parser()):
            flags = [o for a in parser._actions if a.help != "==SUPPRESS==" for o in a.option_strings
                     if o.startswith("--") and len(o) > 5 and o != "--help"]
            for flag in flags:
                typo = flag[:3] + flag[4] + flag[3] + flag[5:]
                if typo in flags or any(o.startswith(typo) for o in flags):
                    continue
                message = unrecognized_message(parser, [typo, "1"])
                assert message.startswith(f"unrecognized flag {typo} (did you mean "), (path, message)
                checked += 1
        assert checked > 50

    def test_not_a_flag_keeps_argparse_words(self, capsys: pytest.CaptureFixture[str],
                                             conse_map: Path) -> None:
        rc, _, err = run_main(capsys, "info", str(conse_map), "extra")
        assert rc == 2
        one_error_line(err, "unrecognized arguments: extra")
        rc, _, err = run_main(capsys, "info", str(conse_map), "--zzzzzzzz")
        assert "did you mean" not in one_error_line(err, "unrecognized flag --zzzzzzzz")
