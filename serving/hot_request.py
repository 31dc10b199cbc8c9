"""What the hand-written request handlers share: the JSON content-type rule and the step body's parse.

A module of its own, below :mod:`serving.dependencies` and :mod:`serving.step_route`, so that both can
import it (the create route's ``require_json`` and the step route use the same rule) without the two
importing each other (that circle was broken by a lazy import before).
"""

from __future__ import annotations

from fastapi.exceptions import RequestValidationError
from pydantic import ValidationError

from serving.schemas import StepRequest


def is_json_media_type(content_type: str | None) -> bool:
    """FastAPI's rule: ``application/json`` or any ``application/*+json``, parameters ignored."""
    if not content_type:
        return False
    main, _, sub = content_type.split(";", 1)[0].strip().lower().partition("/")
    return main == "application" and (sub == "json" or sub.endswith("+json"))


def not_json_message(content_type: str | None) -> str:
    """How a non-JSON content type is named in the 422 (cut at 100 characters)."""
    return "none" if not content_type else repr(content_type[:100])


def parse_step_request(body: bytes | str, content_type: str | None) -> StepRequest:
    """The body as a :class:`StepRequest`, or a :class:`RequestValidationError` (422) saying what is wrong."""
    if not is_json_media_type(content_type):
        raise RequestValidationError([{"type": "json_type", "loc": ("body",),
                                       "msg": f"the body must be JSON sent with content-type application/json (content-type: {not_json_message(content_type)})"}])
    try:
        return StepRequest.model_validate_json(body)
    except ValidationError as exc:
        raise RequestValidationError([{**e, "loc": ("body", *_untagged(e["loc"]))} for e in exc.errors(include_url=False)]) from None


def _untagged(loc: tuple[int | str, ...]) -> tuple[int | str, ...]:
    """The error's location without the observation's form tag (serving/schemas.py): ``observation.0``,
    ``observation.desired_goal.1``, as the client wrote them, not ``observation.list.0``."""
    if len(loc) >= 2 and loc[0] == "observation" and loc[1] in ("list", "object"):
        return (loc[0], *loc[2:])
    return loc
