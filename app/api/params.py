"""The parameters of a search, one rule for every query endpoint: each may be given in the query string, and
``POST /v1/search`` (a multipart upload) also takes them as form fields. Given in both places they must agree,
else 422 saying so; ``GET /v1/shapes/{id}/similar`` has no body, so there the query string is the only place.

``explain`` names what to explain: ``top`` (the best match). It used to take a shape id, which read like a
switch (``explain=1`` explained shape 1, not the top match): a shape id goes in ``explain_shape_id`` now, and
``explain=<id>`` still works, deprecated in the OpenAPI schema.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Any, Literal, TypeVar

from fastapi import Form, Query

from app.api.deps import MAX_ID
from app.api.uploads import check_top_k, clean_text
from app.errors import InvalidInput
from app.services.search import EXPLAIN_TOP

DEFAULT_TOP_K = 10
T = TypeVar("T")

TOP_K_HELP = f"matches to return (default {DEFAULT_TOP_K}), at most SPARSESHAPE_TOP_K_MAX (default 100)"
LABEL_HELP = "only shapes with this label"
_EXPLAIN_HELP = (
    "`top`: add the per-vertex reconstruction error of the query under the best match's dictionary. "
    "Deprecated: a shape id here (use `explain_shape_id`)."
)
_EXPLAIN_ID_HELP = "a shape id: add the per-vertex reconstruction error of the query under its dictionary"
# `explain` is read as text so that `explain=true` gets a message naming the two accepted forms; the schema
# says what those are, the old shape-id form marked deprecated (JSON Schema's `deprecated`, OpenAPI 3.1).
# The whole parameter is not: `explain=top` is its current use.
_EXPLAIN_SCHEMA: dict[str, Any] = {
    "anyOf": [
        {"type": "string", "enum": [EXPLAIN_TOP]},
        {"type": "integer", "minimum": 1, "maximum": MAX_ID, "deprecated": True},
    ]
}


@dataclass(frozen=True)
class SearchParams:
    """A search's validated parameters. ``explain``: ``"top"``, a shape id, or None."""

    top_k: int
    label: str | None
    explain: int | Literal["top"] | None


def one_place(name: str, form: T | None, query: T | None) -> T | None:
    """The value of ``name`` from the form or the query string; ``InvalidInput`` when both differ."""
    if form is not None and query is not None and form != query:
        raise InvalidInput(
            f"{name} was given twice and differs: {form!r} as a form field and {query!r} in the query string; "
            "give it in one place"
        )
    return form if form is not None else query


def parse_explain(value: str | None, shape_id: int | None) -> int | Literal["top"] | None:
    """``explain`` (``top``, or a shape id: deprecated) and ``explain_shape_id`` as one value."""
    explain: int | Literal["top"] | None = None
    if value is not None:
        text = value.strip()
        if text.lower() == EXPLAIN_TOP:
            explain = "top"  # EXPLAIN_TOP
        elif text.isascii() and text.isdigit() and 1 <= int(text) <= MAX_ID:
            explain = int(text)  # the old form, kept working
        else:
            raise InvalidInput(
                f"explain must be 'top' (explain the best match), got {value[:40]!r}; "
                "to explain a given shape pass explain_shape_id=<shape id>"
            )
    if shape_id is None:
        return explain
    if explain is not None and explain != shape_id:
        raise InvalidInput(
            f"explain={value!r} and explain_shape_id={shape_id} name different shapes; give one of them"
        )
    return shape_id


def search_params(
    top_k: int | None, label: str | None, explain: str | None, explain_shape_id: int | None, top_k_max: int
) -> SearchParams:
    """Validated ``SearchParams`` from values already merged from their two places (``one_place``)."""
    k = check_top_k(DEFAULT_TOP_K if top_k is None else top_k, top_k_max)
    return SearchParams(k, clean_text(label, "label") or None, parse_explain(explain, explain_shape_id))


class UploadSearchParams:
    """``POST /v1/search``'s parameters, each as a form field or in the query string (a FastAPI dependency)."""

    def __init__(
        self,
        top_k: Annotated[int | None, Form(description=TOP_K_HELP)] = None,
        label: Annotated[str | None, Form(max_length=255, description=LABEL_HELP)] = None,
        explain: Annotated[
            str | None, Form(max_length=64, description=_EXPLAIN_HELP, json_schema_extra=_EXPLAIN_SCHEMA)
        ] = None,
        explain_shape_id: Annotated[
            int | None, Form(ge=1, le=MAX_ID, description=_EXPLAIN_ID_HELP)
        ] = None,
        top_k_in_query: Annotated[int | None, Query(alias="top_k", description=TOP_K_HELP)] = None,
        label_in_query: Annotated[str | None, Query(alias="label", max_length=255, description=LABEL_HELP)] = None,
        explain_in_query: Annotated[
            str | None,
            Query(alias="explain", max_length=64, description=_EXPLAIN_HELP, json_schema_extra=_EXPLAIN_SCHEMA),
        ] = None,
        explain_shape_id_in_query: Annotated[
            int | None, Query(alias="explain_shape_id", ge=1, le=MAX_ID, description=_EXPLAIN_ID_HELP)
        ] = None,
    ) -> None:
        self.top_k = one_place("top_k", top_k, top_k_in_query)
        self.label = one_place("label", label, label_in_query)
        self.explain = one_place("explain", explain, explain_in_query)
        self.explain_shape_id = one_place("explain_shape_id", explain_shape_id, explain_shape_id_in_query)

    def validated(self, top_k_max: int) -> SearchParams:
        return search_params(self.top_k, self.label, self.explain, self.explain_shape_id, top_k_max)
