"""`epg ask MAP "SENTENCE"`: answer directly, or ask "which one?" when the answer is in several places."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from epg.cli.args import float_in, http_url, non_negative_float, positive_float, print_json
from epg.cli.search_args import add_search_options, check_text_argument, hit_line, open_search, save_grid
from epg.errors import EpgError
from epg.io.text import printable
from epg.tasks.answers import ask_answer
from epg.tasks.disambiguate import disambiguate
from epg.tasks.extract import query_from_sentence


def add_parser(sub: Any) -> argparse.ArgumentParser:
    p = sub.add_parser("ask", help="ask a question; disambiguate when needed", description=__doc__)
    add_search_options(p)
    p.set_defaults(k=10)
    p.add_argument("sentence", help='e.g. "Where is my red backpack?"')
    p.add_argument("--llm-url", type=http_url, metavar="URL",
                   help="OpenAI-compatible endpoint to extract the query (e.g. http://127.0.0.1:8080/v1)")
    p.add_argument("--llm-model", default="default", help="model name sent to the endpoint")
    p.add_argument("--llm-timeout", type=positive_float(3600.0), default=10.0, help="seconds (10)")
    p.add_argument("--overlap", type=float_in(0, 1), default=0.1,
                   help="views sharing more than this part of the smaller view show the same place (0.1)")
    p.add_argument("--margin", type=non_negative_float(100.0), default=0.7,
                   help="results count when above best - MARGIN * (best - median score) (0.7)")
    return p


def run(args: argparse.Namespace) -> int:
    check_text_argument(args.sentence, "a question",
                        "to ask with a picture, use 'epg query MAP --image PATH' or 'epg locate'")
    search = open_search(args)
    llm = {"model": args.llm_model, "timeout_s": args.llm_timeout} if args.llm_url else {}
    query = query_from_sentence(args.sentence, args.llm_url,
                                warn=lambda m: print(f"epg ask: {printable(m)}", file=sys.stderr), **llm)
    result = disambiguate(search, query, k=args.k, margin=args.margin, overlap_threshold=args.overlap)
    reps = [g.representative for g in result.groups]
    if args.save_grid and reps:
        save_grid(search, reps, args.save_grid, args.data_root,
                  [f"[{i + 1}] node {h.node} score {h.score:.3f}" for i, h in enumerate(reps)])
    if args.json:
        print_json(ask_answer(result, args.sentence))
        return 0
    print(f'looking for "{printable(query)}"')
    if not result.candidates and result.reason is None:
        print("nothing found: the map is empty")
        return 1
    if not result.found:
        print(printable(result.not_found_message()))
        return 0
    if not result.ambiguous:
        print("found it:")
        print(hit_line(1, reps[0]))
        return 0
    print(f"Which one? I found {len(reps)} places that do not see the same thing:")
    for i, hit in enumerate(reps, 1):
        print(hit_line(i, hit) + f"  ({len(result.groups[i - 1].members)} views)")
    choice = _read_choice(len(reps))
    print("going with:")
    print(hit_line(choice, reps[choice - 1]))
    return 0


def _read_choice(n: int) -> int:
    """The user's pick 1..n from the terminal (EOF or a bad answer is a clear error)."""
    try:
        answer = input(f"your choice [1-{n}]: ")
    except EOFError:
        raise EpgError("no choice given (stdin closed); use --json to get the groups") from None
    try:
        value = int(answer.strip())
    except ValueError:
        raise EpgError(f"'{answer.strip()}' is not a number between 1 and {n}") from None
    if not 1 <= value <= n:
        raise EpgError(f"choice {value} is not between 1 and {n}")
    return value
