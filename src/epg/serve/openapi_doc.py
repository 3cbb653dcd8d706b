"""docs/api.md, written from the server's own OpenAPI schema so the page cannot drift from the code.

    python -m epg.serve.openapi_doc docs/api.md     # regenerate (no argument: print to stdout)

The schema is what `create_app` declares (routes, request and answer models, error answers);
no map is loaded to produce it. The version is left out so the page changes only when the API
does. tests/test_docs.py fails when the committed page differs from what this writes.
"""

from __future__ import annotations

import json
import sys
from typing import Any

from epg.io.atomic import write_text_atomic
from epg.serve.app import create_app
from epg.serve.service import MapService

REF_PREFIX = "#/components/schemas/"
CONSTRAINTS = ("minimum", "exclusiveMinimum", "maximum", "exclusiveMaximum", "minLength",
               "maxLength", "minItems", "maxItems", "pattern")
REGENERATE = "python -m epg.serve.openapi_doc docs/api.md"


def api_schema() -> dict[str, Any]:
    """The OpenAPI schema `epg serve` publishes at /openapi.json (routes only, no map)."""
    return create_app(MapService.__new__(MapService)).openapi()


def _cell(text: str) -> str:
    return " ".join(text.split()).replace("|", "\\|")


def type_name(schema: dict[str, Any]) -> str:
    """A short type for a JSON schema: `list[Hit]`, `integer \\| null`, links to named schemas."""
    if "$ref" in schema:
        name = schema["$ref"].removeprefix(REF_PREFIX)
        return f"[{name}](#{name.lower()})"
    for key in ("anyOf", "oneOf"):
        if key in schema:
            return " | ".join(type_name(s) for s in schema[key])
    if "const" in schema:
        return f"`{json.dumps(schema['const'])}`"
    if "enum" in schema:
        return " | ".join(f"`{json.dumps(v)}`" for v in schema["enum"])
    kind = schema.get("type", "any")
    if kind == "array":
        if "prefixItems" in schema:
            return "[" + ", ".join(type_name(s) for s in schema["prefixItems"]) + "]"
        return f"list[{type_name(schema.get('items', {}))}]"
    if kind == "object" and isinstance(schema.get("additionalProperties"), dict):
        return f"dict[string, {type_name(schema['additionalProperties'])}]"
    if kind == "string" and schema.get("format") == "binary":
        return "file"
    return str(kind)


def _notes(schema: dict[str, Any]) -> str:
    parts = [schema.get("description", "")]
    parts += [f"{key} {schema[key]:g}" if isinstance(schema[key], float) else f"{key} {schema[key]}"
              for key in CONSTRAINTS if key in schema]
    if "default" in schema:
        parts.append(f"default `{json.dumps(schema['default'])}`")
    if "examples" in schema:
        parts.append("e.g. " + ", ".join(f"`{json.dumps(v)}`" for v in schema["examples"]))
    return "; ".join(p for p in parts if p)


def fields_table(schema: dict[str, Any]) -> list[str]:
    """A Markdown table of an object schema's fields (name, type, required, notes)."""
    properties = schema.get("properties", {})
    if not properties:
        return [f"Type: {_cell(type_name(schema))}."]
    required = set(schema.get("required", []))
    rows = ["| field | type | required | notes |", "|---|---|---|---|"]
    rows += [f"| `{name}` | {_cell(type_name(field))} | {'yes' if name in required else 'no'} | "
             f"{_cell(_notes(field))} |" for name, field in properties.items()]
    if schema.get("additionalProperties") is False:
        rows.append("\nNo other fields (a request that sends others is refused, 422).")
    return rows


def _response_row(status: str, response: dict[str, Any]) -> str:
    content = response.get("content", {})
    answers = [type_name(c["schema"]) if "schema" in c else f"`{t}`" for t, c in content.items()]
    return f"| {status} | {_cell(', '.join(answers) or '-')} | {_cell(response.get('description', ''))} |"


def shared_responses(schema: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """The error answers every operation declares alike (listed once, not per endpoint)."""
    operations = [op for methods in schema.get("paths", {}).values() for op in methods.values()]
    if not operations:
        return {}
    first = operations[0].get("responses", {})
    return {status: response for status, response in first.items()
            if not status.startswith("2")
            and all(op.get("responses", {}).get(status) == response for op in operations)}


def _operation(method: str, path: str, op: dict[str, Any], shared: dict[str, Any]) -> list[str]:
    lines = [f"### `{method.upper()} {path}`", "", " ".join(op.get("description", "").split()), ""]
    parameters = op.get("parameters", [])
    if parameters:
        lines += ["| parameter | in | type | required | notes |", "|---|---|---|---|---|"]
        lines += [f"| `{p['name']}` | {p['in']} | {_cell(type_name(p.get('schema', {})))} | "
                  f"{'yes' if p.get('required') else 'no'} | {_cell(_notes(p.get('schema', {})))} |"
                  for p in parameters]
        lines.append("")
    for content_type, body in op.get("requestBody", {}).get("content", {}).items():
        schema = body.get("schema", {})
        if "$ref" in schema:
            lines += [f"Body `{content_type}`: {type_name(schema)}.", ""]
        else:
            lines += [f"Body `{content_type}`:", "", *fields_table(schema), ""]
    lines += ["| status | answer | meaning |", "|---|---|---|"]
    lines += [_response_row(status, response) for status, response in op.get("responses", {}).items()
              if status not in shared]
    return [*lines, ""]


def api_markdown(schema: dict[str, Any] | None = None) -> str:
    """docs/api.md for `schema` (default: the server's, `api_schema()`)."""
    schema = schema if schema is not None else api_schema()
    info = schema.get("info", {})
    lines = [f"# HTTP API: {info.get('title', '')}", "",
             f"<!-- Generated from the server's OpenAPI schema by `{REGENERATE}`; do not edit. "
             "tests/test_docs.py fails when this page and the code disagree. -->", "",
             " ".join(info.get("description", "").split()), "",
             "A running server also serves this schema at `/openapi.json` and an interactive page "
             "at `/docs`. With `--token`, every `/api` call needs `Authorization: Bearer TOKEN` "
             "(401 otherwise). Every error is a 4xx with one line of JSON, `{\"error\": \"...\"}` "
             "([ErrorAnswer](#erroranswer)).", ""]
    shared = shared_responses(schema)
    if shared:
        lines += ["Every endpoint may answer:", "", "| status | answer | meaning |", "|---|---|---|",
                  *(_response_row(status, response) for status, response in shared.items()), ""]
    lines += ["## Endpoints", ""]
    for path, methods in schema.get("paths", {}).items():
        for method, op in methods.items():
            lines += _operation(method, path, op, shared)
    lines += ["## Schemas", ""]
    for name, component in sorted(schema.get("components", {}).get("schemas", {}).items()):
        description = " ".join(component.get("description", "").split())
        lines += [f"### {name}", "", *([description, ""] if description else []),
                  *fields_table(component), ""]
    return "\n".join(lines).rstrip() + "\n"


def main(argv: list[str] | None = None) -> int:
    """Write docs/api.md to the one path given, or print it when none is."""
    args = sys.argv[1:] if argv is None else argv
    if len(args) > 1 or (args and args[0].startswith("-")):
        print(f"usage: {REGENERATE.replace('docs/api.md', '[OUT.md]')}", file=sys.stderr)
        return 2
    text = api_markdown()
    if args:
        write_text_atomic(args[0], text, suffixes=(".md",))
    else:
        sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
