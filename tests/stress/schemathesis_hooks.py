"""Schemathesis hooks for fuzzing a running `tessera serve` (scripts/fuzz_api.sh): besides the strings the
OpenAPI document describes, put lone UTF-16 surrogates into JSON bodies (keys and values) and digits that are
not ASCII ('²', '٣') into stream positions and integer query parameters, which Python's str methods and
int() disagree on.  Load with SCHEMATHESIS_HOOKS=tests.stress.schemathesis_hooks."""

from __future__ import annotations

import copy

import schemathesis
from hypothesis import strategies as st

LONE_SURROGATES = st.sampled_from(["\ud800", "\udfff", "a\udc00", "\udbffz", "x\ud83d"])
# isdigit() is True for all of these, int() refuses all but the Arabic-Indic and Devanagari ones
UTF8_DIGITS = st.sampled_from(["²", "¹", "1²", "³", "٣", "١٢", "७", "¼", "①"])
LATIN1_DIGITS = st.sampled_from(["²", "¹", "1²", "³", "²³", "9¹"])  # HTTP header values are latin-1
INT_QUERY = ("after", "offset", "limit")


def _strings(node, path=()):
    # (path, is_key) of every string key and value in a JSON document
    if isinstance(node, dict):
        for k, v in node.items():
            yield path + (k,), True
            yield from _strings(v, path + (k,))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from _strings(v, path + (i,))
    elif isinstance(node, str):
        yield path, False


def _with_surrogate(body, pick: int, bad: str):
    spots = list(_strings(body))
    if not spots:
        return {"scene": {"materials": {bad: {"diffuse": [1, 1, 1]}}}} if not isinstance(body, (str, bytes)) else body
    path, is_key = spots[pick % len(spots)]
    body = copy.deepcopy(body)
    parent = body
    for step in path[:-1]:
        parent = parent[step]
    last = path[-1] if path else None
    if last is None:
        return bad
    if is_key:
        parent[last + bad] = parent.pop(last)
    else:
        parent[last] = parent[last] + bad
    return body


JSON_BODIES = {("POST", "/v1/jobs"), ("POST", "/v1/batches")}  # the others are raw bytes or multipart


@schemathesis.hook
def flatmap_body(context, body):
    op = getattr(context, "operation", None)
    if op is None or (op.method.upper(), op.path) not in JSON_BODIES or not isinstance(body, (dict, list)):
        return st.just(body)
    return st.one_of(st.just(body), st.builds(_with_surrogate, st.just(body), st.integers(0, 1 << 16),
                                              LONE_SURROGATES))


@schemathesis.hook
def flatmap_query(context, query):
    query = dict(query or {})
    return st.one_of(st.just(query), st.builds(lambda k, v: {**query, k: v}, st.sampled_from(INT_QUERY),
                                               UTF8_DIGITS))


@schemathesis.hook
def flatmap_headers(context, headers):
    headers = dict(headers or {})
    return st.one_of(st.just(headers), st.builds(lambda v: {**headers, "Last-Event-ID": v}, LATIN1_DIGITS))
