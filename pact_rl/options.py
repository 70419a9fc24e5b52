"""Options that cannot be misread: ``KEY=VALUE`` settings parsed and checked against the signature
of the factory they go to.

Every door that takes a proposer's or a reviewer's own options goes through :func:`check_options`:
``pact-rl evaluate --proposer-option`` / ``--reviewer-option``, ``harvest-proposals
--proposer-option``, ``diagnose-review --reviewer-option``, and in Python ``make_proposer``,
``make_reviewer`` and ``EvalConfig`` (so the evaluation recipe's ``proposer.options`` and
``review.options`` too). It returns the parsed options, which is what the records keep
(``eval_info.json`` writes ``"bf16": false``, never ``"False"``).

*Values.* A string is parsed against the parameter's annotation (without one, the type of a
``bool``/``int``/``float``/``str`` default), see :func:`parse_option_value`:

* ``bool``: ``true/false``, ``1/0``, ``yes/no``, ``on/off`` in any case (``bool("False")`` is
  True; this is not);
* ``int``, ``float``; ``str`` as given (a JSON-quoted ``"max_tokens"`` is unquoted);
* ``X | None``: ``none`` or ``null`` (any case) is ``None``, anything else is read as ``X``;
  other unions try bool, int, float, choices, JSON containers, then str, in that order;
* ``Literal[...]``: one of the choices;
* ``list``/``tuple``/``dict`` (and ``Sequence``/``Mapping``): JSON;
* no annotation and no typed default: JSON, else the string (the old ``KEY=VALUE`` rule).

A value that is already typed (the Python API, a JSON config) passes through unchanged when it
matches a declared annotation (an ``int`` for a ``float``, a path-like for a ``str``) and is
refused otherwise. A bad value is refused in one line naming the key, what was expected and
what came.

*Keys.* An unknown key is refused with the known keys and the close matches
(:func:`difflib.get_close_matches`); a missing required key is named, with an example where the
factory gives one.

*Where ``**kwargs`` go.* A factory that passes ``**options`` on to a class or function declares
it with :func:`forwards_to` (e.g. ``@forwards_to("pact_rl.modules.reviewers:VLMReviewer")``;
a ``"module:attr"`` path is imported only when the options are checked); its accepted keys are
then its own keyword parameters plus the target's (followed again if the target forwards too).
A registered user factory with ``**kwargs`` and no declared target accepts any key: there is
nothing to check it against (its string values are read as JSON, else kept as strings).

*Per-parameter rules.* ``typing.Annotated[T, Option(parse=..., example=...)]``: ``parse(value,
field=label)`` replaces the type rule (the policy's ``bf16`` uses
:func:`pact_rl.precision.bf16_setting`), ``example`` is shown when the key is required and missing.

Examples:
    >>> from typing import Annotated
    >>> def factory(task: str, *, checkpoint: Annotated[str, Option(example="tiny-transfer-cube")],
    ...             steps: int = 10, fast: bool = False):
    ...     ...
    >>> check_options(factory, {"checkpoint": "c", "steps": "2", "fast": "No"}, supplied=("task",))
    {'checkpoint': 'c', 'steps': 2, 'fast': False}
    >>> check_options(factory, {"checkpoint": "c", "stpes": "2"}, supplied=("task",))
    Traceback (most recent call last):
    ...
    ValueError: --proposer-option stpes: unknown key; did you mean steps? known keys: checkpoint, fast, steps
"""

from __future__ import annotations

import collections.abc
import difflib
import importlib
import inspect
import json
import numbers
import os
import types
import typing
from dataclasses import dataclass
from typing import Any, Callable, Iterable

__all__ = ["Option", "OptionSpec", "OptionSignature", "forwards_to", "option_signature", "parse_option_value",
           "check_options", "TRUE_WORDS", "FALSE_WORDS"]

TRUE_WORDS = ("true", "1", "yes", "on")
FALSE_WORDS = ("false", "0", "no", "off")
_NONE_WORDS = ("none", "null")
_EMPTY = inspect.Parameter.empty
_UNIONS = (typing.Union, types.UnionType)
_SEQUENCES = (list, tuple, collections.abc.Sequence, collections.abc.MutableSequence)
_MAPPINGS = (dict, collections.abc.Mapping, collections.abc.MutableMapping)


@dataclass(frozen=True)
class Option:
    """Per-parameter metadata, given as ``typing.Annotated[T, Option(...)]``.

    Args:
        parse: ``parse(value, field=label) -> value`` used instead of the type rule (raises
            ``ValueError`` naming ``field``), e.g. :func:`pact_rl.precision.bf16_setting`.
        example: a value shown when the key is required and missing (``checkpoint=<example>``).
    """

    parse: Callable[..., Any] | None = None
    example: str | None = None


@dataclass(frozen=True)
class OptionSpec:
    """One accepted keyword: its annotation (``Annotated`` stripped; ``empty`` when there is none
    or it cannot be resolved), default (``empty`` when required) and :class:`Option` metadata."""

    name: str
    annotation: Any = _EMPTY
    default: Any = _EMPTY
    option: Option | None = None

    @property
    def required(self) -> bool:
        return self.default is _EMPTY


@dataclass(frozen=True)
class OptionSignature:
    """The keywords a factory accepts (``params``, in signature order) and whether it accepts any
    other key too (``open``: a ``**kwargs`` with no declared target)."""

    params: dict[str, OptionSpec]
    open: bool


def forwards_to(target: Callable | str):
    """Decorator: the factory's ``**kwargs`` go to ``target`` (a class, a function or a
    ``"module:attr"`` path), so :func:`option_signature` follows them there.

    Examples:
        >>> class Reviewer:
        ...     def __init__(self, *, temperature: float = 0.0): ...
        >>> @forwards_to(Reviewer)
        ... def reviewer_factory(**options):
        ...     return Reviewer(**options)
        >>> list(option_signature(reviewer_factory).params)
        ['temperature']
    """

    def mark(factory):
        factory.options_target = target
        return factory

    return mark


def _resolve(target):
    if isinstance(target, str):
        module, sep, attr = target.partition(":")
        if not sep or not module or not attr:
            raise ValueError(f"forwards_to: expected 'module:attr', got {target!r}")
        return getattr(importlib.import_module(module), attr)
    return target


def _signature(f) -> inspect.Signature | None:
    try:
        return inspect.signature(f, eval_str=True)
    except (NameError, SyntaxError, TypeError, AttributeError):  # an annotation that cannot be resolved here
        try:
            return inspect.signature(f)
        except (TypeError, ValueError):
            return None
    except ValueError:  # no signature (a builtin)
        return None


def _spec(p: inspect.Parameter) -> OptionSpec:
    ann, option = p.annotation, None
    if isinstance(ann, str):  # unresolved string annotation: fall back to the default's type
        ann = _EMPTY
    if typing.get_origin(ann) is typing.Annotated:
        ann, *meta = typing.get_args(ann)
        option = next((m for m in meta if isinstance(m, Option)), None)
    return OptionSpec(p.name, ann, p.default, option)


def option_signature(factory: Callable) -> OptionSignature:
    """The keyword options ``factory`` accepts: its keyword-capable parameters, then (when it has
    ``**kwargs`` and a :func:`forwards_to` target) the target's, recursively; the factory's own
    parameter wins over a target's of the same name. Positional-only and ``*args`` parameters
    are not options. A ``**kwargs`` without a target makes the signature ``open``."""
    params: dict[str, OptionSpec] = {}
    seen: set[int] = set()
    f = factory
    while True:
        if id(f) in seen:
            raise ValueError(f"forwards_to: {getattr(factory, '__name__', factory)!r} forwards in a cycle")
        seen.add(id(f))
        sig = _signature(f)
        if sig is None:
            return OptionSignature(params, open=True)
        var_keyword = False
        for p in sig.parameters.values():
            if p.kind is p.VAR_KEYWORD:
                var_keyword = True
            elif p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY):
                params.setdefault(p.name, _spec(p))
        if not var_keyword:
            return OptionSignature(params, open=False)
        target = getattr(f, "options_target", None)
        if target is None:
            return OptionSignature(params, open=True)
        f = _resolve(target)


# ----------------------------------------------------------------------------------------- values
def _describe(ann) -> str:
    origin, args = typing.get_origin(ann), typing.get_args(ann)
    if ann is type(None) or ann is None:
        return "none"
    if origin in _UNIONS:
        return " or ".join(dict.fromkeys(_describe(a) for a in args))
    if origin is typing.Literal:
        return "one of " + ", ".join(str(a) for a in args)
    if ann is bool:
        return "a bool (true/false, 1/0, yes/no, on/off)"
    if ann is int:
        return "an int"
    if ann is float:
        return "a number"
    if ann is str:
        return "a string"
    if (origin or ann) in _SEQUENCES:
        return "a JSON list"
    if (origin or ann) in _MAPPINGS:
        return "a JSON object"
    return f"a {getattr(ann, '__name__', str(ann))}"


def _matches(value, ann) -> bool:
    """Whether an already typed ``value`` fits the declared annotation ``ann``."""
    origin, args = typing.get_origin(ann), typing.get_args(ann)
    if ann is _EMPTY or ann is Any:
        return True
    if origin in _UNIONS:
        return any(_matches(value, a) for a in args)
    if ann is type(None) or ann is None:
        return value is None
    if origin is typing.Literal:
        return any(type(value) is type(a) and value == a for a in args)
    if ann is bool:
        return isinstance(value, bool)
    if ann is int:
        return isinstance(value, numbers.Integral) and not isinstance(value, bool)
    if ann is float:
        return isinstance(value, numbers.Real) and not isinstance(value, bool)
    if ann is str:
        return isinstance(value, (str, os.PathLike))
    cls = origin or ann
    if cls in _SEQUENCES:
        return isinstance(value, collections.abc.Sequence) and not isinstance(value, (str, bytes))
    if cls in _MAPPINGS:
        return isinstance(value, collections.abc.Mapping)
    if isinstance(cls, type):
        try:
            return isinstance(value, cls)
        except TypeError:
            return True
    return True  # a typing construct this module does not read (Callable, TypeVar, ...): not checked


def _rank(ann) -> int:
    """Order in which a union's members are tried on a string: the most specific first."""
    if ann is bool:
        return 0
    if ann is int:
        return 1
    if ann is float:
        return 2
    if typing.get_origin(ann) is typing.Literal:
        return 3
    if (typing.get_origin(ann) or ann) in _SEQUENCES + _MAPPINGS:
        return 4
    return 6 if ann is str else 5


def _json_or_str(raw: str):
    try:
        return json.loads(raw)
    except json.JSONDecodeError:
        return raw


def _parse_str(raw: str, ann, key: str):
    origin, args = typing.get_origin(ann), typing.get_args(ann)
    word = raw.strip().lower()
    bad = ValueError(f"{key}: expected {_describe(ann)}, got {raw!r}")
    if ann is _EMPTY or ann is Any:
        return _json_or_str(raw)
    if origin in _UNIONS:
        if type(None) in args and word in _NONE_WORDS:
            return None
        for member in sorted((a for a in args if a is not type(None)), key=_rank):
            try:
                return _parse_str(raw, member, key)
            except ValueError:
                continue
        raise bad
    if ann is type(None) or ann is None:
        if word in _NONE_WORDS:
            return None
        raise bad
    if origin is typing.Literal:
        for choice in args:
            try:
                if _parse_str(raw, type(choice), key) == choice:
                    return choice
            except ValueError:
                continue
        raise bad
    if ann is bool:
        if word in TRUE_WORDS:
            return True
        if word in FALSE_WORDS:
            return False
        raise bad
    if ann is int:
        try:
            return int(raw.strip())
        except ValueError:
            raise bad from None
    if ann is float:
        try:
            return float(raw.strip())
        except ValueError:
            raise bad from None
    if ann is str:
        if len(raw) >= 2 and raw[0] == raw[-1] == '"':  # a JSON-quoted string: token_field="max_tokens"
            try:
                value = json.loads(raw)
            except json.JSONDecodeError:
                return raw
            return value if isinstance(value, str) else raw
        return raw
    cls = origin or ann
    if cls in _SEQUENCES + _MAPPINGS:
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            raise bad from None
        if not _matches(value, ann):
            raise bad
        return tuple(value) if cls is tuple else value
    if isinstance(cls, type) and issubclass(cls, os.PathLike):
        return cls(raw) if cls is not os.PathLike else raw
    raise ValueError(f"{key}: expected {_describe(ann)} (settable from Python only), got {raw!r}")


def parse_option_value(raw, annotation=_EMPTY, default=_EMPTY, *, key: str = "value",
                       parse: Callable[..., Any] | None = None):
    """``raw`` read as the parameter ``annotation`` (with default ``default``) asks for.

    Args:
        raw: the value: a string from ``KEY=VALUE`` is parsed (see the module docstring); an
            already typed value is checked against a declared ``annotation`` and returned unchanged.
        annotation: the parameter's annotation (``typing.Annotated`` metadata is read for an
            :class:`Option`); ``inspect.Parameter.empty`` for none.
        default: the parameter's default; without an annotation, a ``bool``/``int``/``float``/``str``
            default gives the type a string is parsed as (typed values are then not checked).
        key: the option's name in the error message (e.g. ``"--proposer-option bf16"``).
        parse: ``parse(raw, field=key)`` used instead of the type rule.

    Raises:
        ValueError: one line naming ``key``, the expected type and what came.

    Examples:
        >>> parse_option_value("No", bool), parse_option_value("2", int), parse_option_value("null", float | None)
        (False, 2, None)
        >>> parse_option_value("1e-3", default=0.5), parse_option_value('{"a": 1}')
        (0.001, {'a': 1})
    """
    if typing.get_origin(annotation) is typing.Annotated:
        annotation, *meta = typing.get_args(annotation)
        parse = parse or next((m.parse for m in meta if isinstance(m, Option)), None)
    if parse is not None:
        return parse(raw, field=key)
    inferred = False
    if annotation is _EMPTY and type(default) in (bool, int, float, str):
        annotation, inferred = type(default), True
    if isinstance(raw, str):
        return _parse_str(raw, annotation, key)
    if inferred or _matches(raw, annotation) or (raw is None and default is None):
        return raw
    raise ValueError(f"{key}: expected {_describe(annotation)}, got {raw!r}")


# ------------------------------------------------------------------------------------------- keys
def _close_matches(key: str, known: list[str]) -> list[str]:
    """The known keys nearest ``key`` (:func:`difflib.get_close_matches`, cutoff 0.6), best first,
    keeping only those about as near as the best (within 0.1 of its similarity)."""
    close = difflib.get_close_matches(key, known, n=3, cutoff=0.6)
    if not close:
        return []
    best = difflib.SequenceMatcher(None, key, close[0]).ratio()
    return [c for c in close if difflib.SequenceMatcher(None, key, c).ratio() >= best - 0.1]


def check_options(factory: Callable, options: dict, *, what: str = "--proposer-option", name: str | None = None,
                  supplied: Iterable[str] = (), defaults: Iterable[str] = ()) -> dict:
    """``options`` parsed against ``factory``'s :func:`option_signature`; a new dict, in order.

    Args:
        factory: the proposer / reviewer factory the options go to.
        options: ``{key: value}``; string values are parsed (:func:`parse_option_value`).
        what: how the user wrote them, the start of each message: ``"--proposer-option"`` gives
            ``--proposer-option stpes: ...``; a Python name (``"proposer_options"``) gives
            ``proposer_options.stpes: ...``.
        name: the factory in the "required" message (e.g. ``"policy proposer"``; default its
            ``__name__``).
        supplied: keys the caller sets itself (the env configuration evaluate passes every
            proposer): not options, refused as such, never missing.
        defaults: keys the caller passes a value for that an option may override (``seed``):
            never missing.

    Raises:
        ValueError: one line: an unknown key (with close matches and the known keys), a key the
            caller sets itself, a bad value, or the missing required keys.
    """
    if not isinstance(options, collections.abc.Mapping):
        raise TypeError(f"{what}: expected a dict of options, got {type(options).__name__}")
    sig = option_signature(factory)
    supplied = set(supplied)
    given = supplied | set(defaults)

    def label(key: str) -> str:
        return f"{what}.{key}" if what.isidentifier() else f"{what} {key}"

    known = sorted(k for k in sig.params if k not in supplied)
    out = {}
    for key, value in options.items():
        if not isinstance(key, str) or not key:
            raise ValueError(f"{what}: expected option names (non-empty strings), got {key!r}")
        if key in supplied:
            raise ValueError(f"{label(key)}: set by the run itself (its own {key} setting), not an option")
        spec = sig.params.get(key)
        if spec is None and sig.open:
            out[key] = parse_option_value(value, key=label(key))
            continue
        if spec is None:
            close = _close_matches(key, known)
            hint = f"; did you mean {' or '.join(close)}?" if close else ";"
            raise ValueError(f"{label(key)}: unknown key{hint} known keys: {', '.join(known) or 'none'}")
        out[key] = parse_option_value(value, spec.annotation, spec.default, key=label(key),
                                      parse=spec.option.parse if spec.option else None)
    missing = [s for k, s in sig.params.items() if s.required and k not in out and k not in given]
    if missing:
        owner = name or getattr(factory, "__name__", type(factory).__name__)
        raise ValueError("; ".join(
            f"{label(s.name)}: required ({owner})"
            + (f", e.g. {s.name}={s.option.example}" if s.option and s.option.example else "")
            for s in missing))
    return out
