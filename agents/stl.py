"""Specifications with a robustness value (negative = falsified), as in S-TaLiRo.

A specification is a property the system should satisfy; its robustness (Fainekos & Pappas'
quantitative semantics of STL) is positive when the property holds and negative when a simulation
violates it. Built in: threshold atoms ``signal < c``, ``signal > c`` and the operators ``not``,
``and``, ``or``, ``always[a,b]`` and ``eventually[a,b]`` (bounds in samples, ``b`` may be ``inf``),
over the signals of a simulation's final ``info``: per-sample arrays in ``info["samples"]`` or
``info["signals"]`` (``name[i]`` picks column ``i``), and the scalar entries (``objective``,
``error_norm``, ...) as one-sample signals. :func:`parse` reads the textual form, e.g.
``"always[0,inf](y < 2) and objective < 1.5"``. Full STL goes through rtamt
(:class:`RtamtSpecification`, optional extra ``lftgym[stl]``).
"""

from __future__ import annotations

import re
from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from lftgym.errors import ConfigError


def available_signals(info: dict) -> list[str]:
    """Names of the signals a specification may use in ``info``."""
    names = [k for k, v in info.items() if isinstance(v, (int, float, np.number))
             and not isinstance(v, bool)]
    for key in ("samples", "signals"):
        names += list(info.get(key) or {})
    return sorted(names)


def get_signal(info: dict, name: str) -> np.ndarray:
    """The signal ``name`` (``name`` or ``name[i]``) of ``info`` as a 1-D float array over time."""
    match = re.fullmatch(r"(\w+)(?:\[(\d+)\])?", name)
    base, column = (match.group(1), match.group(2)) if match else (name, None)
    value = None
    for key in ("samples", "signals"):
        if base in (info.get(key) or {}):
            value = np.asarray(info[key][base], dtype=float)
            break
    else:
        if base in info and base not in ("samples", "signals"):
            value = np.atleast_1d(np.asarray(info[base], dtype=float))
    if value is None:
        raise ConfigError(f"the specification uses signal {base!r}, which the environment does not "
                          f"provide; available: {', '.join(available_signals(info)) or 'none'}")
    if value.ndim == 2 and value.shape[1] == 1 and column is None:
        value = value[:, 0]
    if column is not None:
        if value.ndim != 2 or int(column) >= value.shape[1]:
            raise ConfigError(f"signal {base!r} has shape {value.shape}; column {column} does not exist")
        value = value[:, int(column)]
    if value.ndim != 1:
        raise ConfigError(f"signal {base!r} has {value.shape[1]} channels; pick one as {base}[i]")
    return value


class Specification(ABC):
    """A property with a robustness value: ``robustness(info) < 0`` means falsified."""

    @abstractmethod
    def trace(self, info: dict) -> np.ndarray:
        """Robustness at every sample time (1-D)."""

    @property
    @abstractmethod
    def signals(self) -> set[str]:
        """Names of the signals it reads."""

    def robustness(self, info: dict) -> float:
        """Robustness at time 0."""
        return float(self.trace(info)[0])


@dataclass(frozen=True)
class Atom(Specification):
    """``signal < threshold`` (robustness ``threshold - x``) or ``signal > threshold``."""

    signal: str
    op: str
    threshold: float

    def __post_init__(self) -> None:
        if self.op not in ("<", "<=", ">", ">="):
            raise ConfigError(f"comparison must be <, <=, > or >=, got {self.op!r}")

    def trace(self, info):
        x = get_signal(info, self.signal)
        return self.threshold - x if self.op in ("<", "<=") else x - self.threshold

    @property
    def signals(self):
        return {self.signal}


@dataclass(frozen=True)
class Not(Specification):
    """Negation: robustness ``-rho``."""

    arg: Specification

    def trace(self, info):
        return -self.arg.trace(info)

    @property
    def signals(self):
        return self.arg.signals


@dataclass(frozen=True)
class _Junction(Specification):
    args: tuple[Specification, ...]

    @property
    def signals(self):
        return set().union(*(a.signals for a in self.args))


class And(_Junction):
    """Conjunction: pointwise minimum (one-sample signals broadcast over time)."""

    def trace(self, info):
        return np.minimum.reduce(np.broadcast_arrays(*(a.trace(info) for a in self.args)))


class Or(_Junction):
    """Disjunction: pointwise maximum."""

    def trace(self, info):
        return np.maximum.reduce(np.broadcast_arrays(*(a.trace(info) for a in self.args)))


def _window(x: np.ndarray, a: int, b: float, reduce, neutral: float) -> np.ndarray:
    """``reduce`` of ``x`` over the windows ``[t + a, t + b]`` cut at the end of the trace."""
    n = x.size
    if np.isinf(b):
        suffix = reduce.accumulate(x[::-1])[::-1]
        out = np.full(n, neutral)
        if a < n:
            out[: n - a] = suffix[a:]
        return out
    b = int(b)
    padded = np.concatenate([x, np.full(b + 1, neutral)])
    return reduce.reduce(sliding_window_view(padded, b + 1)[:n, a:], axis=1)


@dataclass(frozen=True)
class _Temporal(Specification):
    arg: Specification
    a: int = 0
    b: float = np.inf

    def __post_init__(self) -> None:
        if not (0 <= self.a <= self.b):
            raise ConfigError(f"a time interval needs 0 <= a <= b, got [{self.a}, {self.b}]")

    @property
    def signals(self):
        return self.arg.signals


class Always(_Temporal):
    """``always[a, b] phi``: minimum of phi's robustness over the next samples ``a..b``."""

    def trace(self, info):
        return _window(self.arg.trace(info), self.a, self.b, np.minimum, np.inf)


class Eventually(_Temporal):
    """``eventually[a, b] phi``: maximum over the next samples ``a..b``."""

    def trace(self, info):
        return _window(self.arg.trace(info), self.a, self.b, np.maximum, -np.inf)


_TOKEN = re.compile(r"\s*(?:(?P<num>[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?|inf)|"
                    r"(?P<name>[A-Za-z_]\w*(?:\[\d+\])?)|(?P<op><=|>=|&&|\|\||[<>()\[\],&|!]))")
_KEYWORDS = {"and": "&", "or": "|", "not": "!", "always": "G", "G": "G", "eventually": "F", "F": "F"}


def parse(text: str) -> Specification:
    """Parse the built-in grammar (see the module docstring) into a :class:`Specification`."""
    tokens, pos = [], 0
    text = text.strip()
    while pos < len(text):
        m = _TOKEN.match(text, pos)
        if not m or m.end() == pos:
            raise ConfigError(f"cannot read the specification at {text[pos:]!r} (in {text!r})")
        kind = m.lastgroup
        tok = m.group(kind)
        if kind == "name" and tok in _KEYWORDS:
            kind, tok = "op", _KEYWORDS[tok]
        tokens.append((kind, {"&&": "&", "||": "|"}.get(tok, tok)))
        pos = m.end()
    spec, rest = _parse_or(tokens, text)
    if rest:
        raise ConfigError(f"unexpected {rest[0][1]!r} in specification {text!r}")
    return spec


def _expect(tokens, tok, text):
    if not tokens or tokens[0][1] != tok:
        raise ConfigError(f"expected {tok!r} in specification {text!r}")
    return tokens[1:]


def _parse_junction(tokens, text, op, cls, parse_arg):
    """``arg (op arg)*`` read with ``parse_arg``: the lone arg, or ``cls`` of all of them."""
    arg, tokens = parse_arg(tokens, text)
    args = [arg]
    while tokens and tokens[0] == ("op", op):
        arg, tokens = parse_arg(tokens[1:], text)
        args.append(arg)
    return (args[0] if len(args) == 1 else cls(tuple(args))), tokens


def _parse_or(tokens, text):
    return _parse_junction(tokens, text, "|", Or, _parse_and)


def _parse_and(tokens, text):
    return _parse_junction(tokens, text, "&", And, _parse_unary)


def _parse_unary(tokens, text):
    if not tokens:
        raise ConfigError(f"specification {text!r} ends too early")
    kind, tok = tokens[0]
    if (kind, tok) == ("op", "!"):
        arg, tokens = _parse_unary(tokens[1:], text)
        return Not(arg), tokens
    if kind == "op" and tok in ("G", "F"):
        tokens, a, b = tokens[1:], 0, np.inf
        if tokens and tokens[0] == ("op", "["):
            if len(tokens) < 5 or tokens[1][0] != "num" or tokens[3][0] != "num":
                raise ConfigError(f"a time interval reads [a, b] with numbers, in {text!r}")
            a, b = float(tokens[1][1]), float(tokens[3][1])
            tokens = _expect(tokens[2:], ",", text)
            tokens = _expect(tokens[1:], "]", text)
            if a != int(a) or (np.isfinite(b) and b != int(b)):
                raise ConfigError(f"time bounds are sample counts (integers), got [{a}, {b}]")
        arg, tokens = _parse_unary(tokens, text)
        return (Always if tok == "G" else Eventually)(arg, int(a), b), tokens
    if (kind, tok) == ("op", "("):
        spec, tokens = _parse_or(tokens[1:], text)
        return spec, _expect(tokens, ")", text)
    if kind == "name" and len(tokens) >= 3 and tokens[1][1] in ("<", "<=", ">", ">=") \
            and tokens[2][0] == "num":
        return Atom(tok, tokens[1][1], float(tokens[2][1])), tokens[3:]
    raise ConfigError(f"expected a comparison such as 'objective < 2.0' at {tok!r} in {text!r}")


class RtamtSpecification(Specification):
    """A full STL specification evaluated by rtamt (discrete time, one sample per time unit).

    Parameters
    ----------
    text : str
        The rtamt specification, e.g. ``"always[0:10](y <= 2.0)"``.
    signals : sequence of str
        The variables it uses (each read with :func:`get_signal`).
    """

    def __init__(self, text: str, signals) -> None:
        try:
            import rtamt
        except ImportError as exc:
            raise ConfigError("full STL needs the optional rtamt package: pip install 'lftgym[stl]' "
                              "(or use the built-in grammar of agents.stl.parse)") from exc
        self.text = text
        self._signals = tuple(signals)
        spec = rtamt.StlDiscreteTimeSpecification()
        for name in self._signals:
            spec.declare_var(name, "float")
        spec.spec = text
        spec.parse()
        self._spec = spec

    @property
    def signals(self):
        return set(self._signals)

    def trace(self, info):
        data = np.broadcast_arrays(*(get_signal(info, s) for s in self._signals))
        dataset = {"time": list(range(data[0].size))}
        dataset.update({s: d.tolist() for s, d in zip(self._signals, data)})
        return np.array([v for _, v in self._spec.evaluate(dataset)], dtype=float)


def as_specification(spec) -> Specification:
    """A :class:`Specification` from itself or from the built-in textual grammar."""
    if isinstance(spec, Specification):
        return spec
    if isinstance(spec, str):
        return parse(spec)
    raise ConfigError(f"a specification is a string or a Specification, got {type(spec).__name__}")
