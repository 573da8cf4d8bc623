"""`mjxgrip config`: the resolved task as TOML, each key with its unit, allowed range and meaning.

Nothing here is a hand-written copy of config.py: the documentation of every key is generated
from the spec dataclasses' own source. The meaning is the key's comment in config.py (on its
line, or the comment block just above it) or, for the finger's parameters, the attribute's
line in `geometry.FingerParams`'s docstring; the allowed range comes from the
`_check_range` / `_check_choice` calls of the spec's `__post_init__` (and
`geometry.PARAM_BOUNDS` for the finger's parameters); the unit from the key's suffix (config
keys carry it: `_mm`, `_deg`, `_s`, ...). The printed TOML loads back as the same task.
"""

from __future__ import annotations

import ast
import dataclasses
import inspect
import io
import json
import math
import re
import tokenize
import typing
from typing import Any

from mjxgrip import config

__all__ = ["KeyDoc", "key_docs", "task_to_toml"]

# key suffix -> unit, longest first
_UNITS = (
    ("_kg_m3", "kg/m^3"),
    ("_mm_s", "mm/s"),
    ("_mpa", "MPa"),
    ("_deg", "deg"),
    ("_rad", "rad"),
    ("_kg", "kg"),
    ("_mm", "mm"),
    ("_px", "px"),
    ("_s", "s"),
    ("_n", "N"),
    ("_m", "m"),
)


@dataclasses.dataclass(frozen=True)
class KeyDoc:
    """The documentation of one config key.

    Attributes:
      unit: from the key's suffix ("" when it has none).
      allowed: the allowed values as the checks state them, e.g. "[0.0001, 0.01]" or "one of
        ['m', 'mm', 'in']"; "" when the spec checks none.
      meaning: one line; "" when the source has no comment for the key.
      bounds: the literal (lo, hi) of a range check in the spec's `__post_init__`, else None.
    """

    unit: str
    allowed: str
    meaning: str
    bounds: tuple[float, float] | None = None


def _unit(name: str) -> str:
    for suffix, unit in _UNITS:
        if name.endswith(suffix):
            return unit
    return ""


def _comments(cls: type) -> dict[str, str]:
    """{field: its comment}: the comment on the field's line, else the comment block directly
    above it, joined into one line."""
    source = inspect.getsource(cls)
    lines = source.splitlines()
    on_line: dict[int, str] = {}
    for tok in tokenize.generate_tokens(io.StringIO(source).readline):
        if tok.type == tokenize.COMMENT:
            on_line[tok.start[0]] = tok.string.lstrip("#").strip()
    body = ast.parse(source).body[0]
    out = {}
    for node in body.body:
        if not (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)):
            continue
        row = node.lineno
        text = on_line.get(row) if not lines[row - 1].lstrip().startswith("#") else None
        if not text:
            block, r = [], row - 1
            while r >= 1 and lines[r - 1].lstrip().startswith("#"):
                block.insert(0, on_line.get(r, ""))
                r -= 1
            text = " ".join(block)
        out[node.target.id] = " ".join(text.split())
    return out


def _literal(node: ast.AST) -> Any:
    """The value of a constant expression (`10 ** 7`, `MAX_SEED`: config's own constants), or
    None for one that depends on the spec (`self.timestep_s`) or a local variable."""
    try:
        return ast.literal_eval(node)
    except ValueError:
        pass
    names = {n.id for n in ast.walk(node) if isinstance(n, ast.Name)}
    plain = all(
        isinstance(
            n,
            ast.BinOp
            | ast.UnaryOp
            | ast.Constant
            | ast.Name
            | ast.operator
            | ast.unaryop
            | ast.expr_context,
        )
        for n in ast.walk(node)
    )
    if not plain or not all(isinstance(getattr(config, n, None), int | float) for n in names):
        return None
    return eval(compile(ast.Expression(node), "<config>", "eval"), {}, vars(config))  # noqa: S307


def _expr(node: ast.AST, local: dict[str, ast.AST] | None = None) -> str:
    """A bound as written, with `self.` dropped (`2 * self.timestep_s` -> `2 * timestep_s`)
    and a local variable replaced by its definition."""
    value = _literal(node)
    if value is not None:
        return repr(value)
    if isinstance(node, ast.Name) and local and node.id in local:
        return f"({_expr(local[node.id])})"
    return ast.unparse(node).replace("self.", "")


def _names(node: ast.AST, loops: dict[str, list[str]]) -> list[str]:
    """The key names a check's name argument stands for (a constant, a loop variable over
    constants, or an f-string like `f"{name}[steps]"`)."""
    if isinstance(node, ast.Constant) and isinstance(node.value, str):
        return [node.value]
    if isinstance(node, ast.Name) and node.id in loops:
        return loops[node.id]
    if isinstance(node, ast.JoinedStr):
        head = node.values[0] if node.values else None
        if isinstance(head, ast.FormattedValue) and isinstance(head.value, ast.Name):
            rest = "".join(v.value for v in node.values[1:] if isinstance(v, ast.Constant))
            return [f"{n}{rest}" for n in loops.get(head.value.id, [])]
        text = "".join(v.value if isinstance(v, ast.Constant) else "{}" for v in node.values)
        return [text]
    return []


def _checks(cls: type) -> dict[tuple[str, str], list[tuple[str, tuple[float, float] | None]]]:
    """{(section, key or key[part]): [(allowed text, literal bounds or None)]} from the checks
    of `cls.__post_init__`."""
    post = getattr(cls, "__post_init__", None)
    out: dict[tuple[str, str], list] = {}
    if post is None:
        return out
    tree = ast.parse(inspect.cleandoc("\n" + inspect.getsource(post)))
    local = {
        n.targets[0].id: n.value
        for n in ast.walk(tree)
        if isinstance(n, ast.Assign) and len(n.targets) == 1 and isinstance(n.targets[0], ast.Name)
    }

    def visit(node: ast.AST, loops: dict[str, list[str]]) -> None:
        if isinstance(node, ast.For) and isinstance(node.target, ast.Name):
            values = _literal(node.iter)
            if isinstance(values, tuple | list) and all(isinstance(v, str) for v in values):
                loops = {**loops, node.target.id: list(values)}
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and len(node.args) >= 4:
            fn, section = node.func.id, _literal(node.args[0])
            if fn in ("_check_range", "r") and len(node.args) == 5:
                lo, hi = node.args[3], node.args[4]
                bounds = (_literal(lo), _literal(hi))
                exact = bounds if None not in bounds else None
                text = f"[{_expr(lo, local)}, {_expr(hi, local)}]"
                for name in _names(node.args[1], loops):
                    out.setdefault((section, name), []).append((text, exact))
            elif fn == "_check_choice":
                choices = _literal(node.args[3])
                if choices is None and isinstance(node.args[3], ast.Name):
                    choices = getattr(config, node.args[3].id, None)  # e.g. FINGER_FIELDS
                text = f"one of {list(choices)}" if choices is not None else _expr(node.args[3])
                for name in _names(node.args[1], loops):
                    out.setdefault((section, name), []).append((text, None))
        for child in ast.iter_child_nodes(node):
            visit(child, loops)

    visit(tree, {})
    return out


def _finger_docs() -> dict[str, tuple[str, str]]:
    """{FingerSpec key: (allowed, meaning)} of the finger's parameters, from
    `geometry.FingerParams`'s docstring and `geometry.PARAM_BOUNDS` (in the key's unit)."""
    from mjxgrip import geometry

    doc = inspect.getdoc(geometry.FingerParams) or ""
    meaning: dict[str, str] = {}
    current = None
    for line in doc.split("Attributes:", 1)[-1].splitlines():
        m = re.match(r"^  (\w+): (.*)$", line)
        if m:
            current = m.group(1)
            meaning[current] = m.group(2)
        elif current and line.startswith("    "):
            meaning[current] += " " + line.strip()
        elif line.strip() == "" and current:
            current = None
    out = {}
    for name, (key, factor, _unit_name) in geometry.SPEC_KEYS.items():
        lo, hi = geometry.PARAM_BOUNDS[name]
        text = re.sub(r"\s*\[(m|rad|N)\]\.?$", "", meaning.get(name, "")).rstrip(".")
        allowed = f"[{lo * factor:.6g}, {hi * factor:.6g}] (geometry.PARAM_BOUNDS)"
        out[key] = (allowed, text)
    return out


def _first_sentence(text: str) -> str:
    return re.split(r"(?<=\.)\s+(?=[A-Z0-9(`\"])", text, maxsplit=1)[0]


def _docstring_mention(cls: type, name: str) -> str:
    """The first sentence of `cls`'s docstring that names `name` in backquotes, or ""."""
    doc = " ".join((inspect.getdoc(cls) or "").split())
    for sentence in re.split(r"(?<=\.)\s+", doc):
        if re.search(rf"`{name}\b", sentence):
            return sentence
    return ""


def key_docs() -> dict[str, dict[str, KeyDoc]]:
    """{section: {key: KeyDoc}} for every key of `TaskSpec`."""
    hints = typing.get_type_hints(config.TaskSpec)
    finger = _finger_docs()
    classes = [hints[f.name] for f in dataclasses.fields(config.TaskSpec)]
    checks: dict[tuple[str, str], list] = {}
    for cls in [*classes, config.TaskSpec]:
        for k, v in _checks(cls).items():
            checks.setdefault(k, []).extend(v)
    docs: dict[str, dict[str, KeyDoc]] = {}
    for section, cls in zip(dataclasses.fields(config.TaskSpec), classes, strict=True):
        comments = _comments(cls)
        sec = {}
        for f in dataclasses.fields(cls):
            allowed, bounds = [], None
            for (where, name), found in checks.items():
                if where != section.name:
                    continue
                if name == f.name:
                    allowed += [a for a, _ in found]
                    bounds = next((b for _, b in found if b is not None), bounds)
                elif name.startswith(f.name + "["):
                    part = name[len(f.name) :].strip("[]")
                    prefix = "each" if part in ("", "{}") else part
                    allowed += [f"{prefix} {a}" for a, _ in found]
            meaning = _first_sentence(comments.get(f.name, ""))
            if section.name == "finger" and f.name in finger:
                allowed.append(finger[f.name][0])
                meaning = meaning or finger[f.name][1]
            meaning = meaning or _docstring_mention(cls, f.name)
            sec[f.name] = KeyDoc(_unit(f.name), "; ".join(dict.fromkeys(allowed)), meaning, bounds)
        docs[section.name] = sec
    return docs


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)  # a JSON string is a TOML basic string
    if isinstance(v, tuple | list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"no TOML form for {v!r}")


def task_to_toml(task: config.TaskSpec, *, comments: bool = True) -> str:
    """The whole task as a TOML config (every key; `load_task` of it gives `task` back), each
    key preceded by a comment with its unit, allowed range and meaning."""
    docs = key_docs() if comments else {}
    lines = [
        "# mjxgrip config: the resolved task (every key). Load it as it is, or keep the keys you",
        "# change: a config file holds overrides of the built-in default task.",
    ]
    for section in dataclasses.fields(task):
        spec = getattr(task, section.name)
        lines += ["", f"[{section.name}]"]
        for f in dataclasses.fields(spec):
            if comments:
                d = docs[section.name][f.name]
                parts = [
                    f"unit {d.unit}" if d.unit else "",
                    f"allowed {d.allowed}" if d.allowed else "",
                    d.meaning,
                ]
                text = " | ".join(p for p in parts if p)
                lines.append(f"# {text}" if text else "#")
            lines.append(f"{f.name} = {_toml_value(getattr(spec, f.name))}")
    return "\n".join(lines) + "\n"
