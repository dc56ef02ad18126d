"""The API reference (docs/api/) has a page for every public module, class and function of sb3_emix.

Read as text, without Sphinx: a new module, or a new public class or function, that the reference
does not list fails here (the Sphinx build, ``python -m sphinx -W``, checks what the pages say).
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = ROOT / "sb3_emix"
API = ROOT / "docs" / "api"

DIRECTIVE = re.compile(
    r"^\.\. (?:py:)?(currentmodule|module|automodule|autosummary|auto\w+|data|class|function)::\s*(\S*)"
)
ROLE = re.compile(r":(?:py:)?\w+:`~?(sb3_emix(?:\.\w+)+)`")


def public_modules() -> dict[str, Path]:
    """Every module of sb3_emix whose dotted name has no private part, by name."""
    modules = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = path.relative_to(ROOT).with_suffix("").parts
        if parts[-1] == "__init__":
            parts = parts[:-1]
        if not any(part.startswith("_") for part in parts):
            modules[".".join(parts)] = path
    return modules


def defined_names(path: Path) -> list[str]:
    """The public classes and functions a module defines at its top level."""
    return [
        node.name
        for node in ast.parse(path.read_text()).body
        if isinstance(node, (ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and not node.name.startswith("_")
    ]


def exports(path: Path) -> dict[str, str]:
    """A package's ``__all__``, each name with the full name it is defined under."""
    tree = ast.parse(path.read_text())
    package = ".".join(path.relative_to(ROOT).parent.parts)
    homes = {
        alias.asname or alias.name: f"{node.module}.{alias.name}"
        for node in tree.body
        if isinstance(node, ast.ImportFrom) and node.module
        for alias in node.names
    }
    names = next(
        (
            ast.literal_eval(node.value)
            for node in tree.body
            if isinstance(node, ast.Assign) and any(getattr(t, "id", None) == "__all__" for t in node.targets)
        ),
        [],
    )
    return {name: homes.get(name, f"{package}.{name}") for name in names}


def read_api(sources: dict[str, str]) -> dict[str, dict[str, set[str]]]:
    """What each API source names, as full names.

    :param sources: file name -> reST text
    :return: file name -> ``modules`` (its ``automodule`` directives), ``pages`` (the entries of its
        ``autosummary`` directives with ``:toctree:``, which get a page each) and ``mentioned``
        (those, the other ``autosummary`` entries, ``auto*``/``py:*`` directives and ``sb3_emix.``
        roles)
    """
    found = {}
    for name, text in sources.items():
        modules, pages, mentioned = set(), set(), set()
        current, block, toctree = None, False, False
        for line in text.splitlines():
            match = DIRECTIVE.match(line)
            if match:
                kind, argument = match.groups()
                block, toctree = kind == "autosummary", False
                if kind in ("currentmodule", "module", "automodule"):
                    current = argument
                    if kind == "automodule":
                        modules.add(argument)
                elif kind != "autosummary" and argument:
                    mentioned.add(argument if argument.startswith("sb3_emix.") else f"{current}.{argument}")
            elif block and line.startswith("   ") and line.strip():
                entry = line.strip()
                if entry.startswith(":"):
                    toctree = toctree or entry.startswith(":toctree:")
                    continue
                entry = entry.lstrip("~")
                full = entry if entry.startswith("sb3_emix.") else f"{current}.{entry}"
                mentioned.add(full)
                if toctree:
                    pages.add(full)
            elif line.strip():
                block = False
            mentioned.update(ROLE.findall(line))
        found[name] = {"modules": modules, "pages": pages, "mentioned": mentioned}
    return found


def api_sources() -> dict[str, str]:
    return {path.name: path.read_text() for path in sorted(API.glob("*.rst"))}


def missing(sources: dict[str, str]) -> list[str]:
    """What the API reference lacks: modules, pages of classes and functions, packages' exports."""
    api = read_api(sources)
    modules = set().union(*(found["modules"] for found in api.values()))
    pages = set().union(*(found["pages"] for found in api.values()))
    problems = [f"module {name} has no page (.. automodule::)" for name in public_modules() if name not in modules]
    for module, path in public_modules().items():
        problems += [f"{module}.{name} has no page" for name in defined_names(path) if f"{module}.{name}" not in pages]
        if path.name == "__init__.py":
            page = api.get(f"{module}.rst", {"mentioned": set()})["mentioned"]
            problems += [
                f"{module}.{name} ({home}) is not listed on {module}.rst"
                for name, home in exports(path).items()
                if home not in page
            ]
    return problems


def test_the_api_reference_has_a_page_for_every_public_module_class_and_function():
    assert len(public_modules()) > 30  # the walk found the library and the zoo
    assert missing(api_sources()) == []


def test_every_page_is_of_a_name_that_exists():
    """No page for a class or function that was renamed or removed (Sphinx would fail to import it)."""
    modules = public_modules()
    pages = set().union(*(found["pages"] for found in read_api(api_sources()).values()))
    stale = []
    for page in sorted(pages):
        module, _, name = page.rpartition(".")
        if module not in modules or name not in defined_names(modules[module]):
            stale.append(page)
    assert stale == []


def test_the_check_sees_a_missing_name():
    sources = api_sources()
    assert "   EMIX\n" in sources["sb3_emix.emix.rst"]
    sources["sb3_emix.emix.rst"] = sources["sb3_emix.emix.rst"].replace("   EMIX\n", "")
    sources["sb3_emix.rst"] = sources["sb3_emix.rst"].replace("   make_team_vec_env\n", "")
    del sources["sb3_emix.envs.lbf.rst"]
    assert sorted(missing(sources)) == [
        "module sb3_emix.envs.lbf has no page (.. automodule::)",
        "sb3_emix.emix.EMIX has no page",
        "sb3_emix.envs.lbf.LBFParallelEnv has no page",
        "sb3_emix.make_team_vec_env (sb3_emix.vec_env.make_team_vec_env) is not listed on sb3_emix.rst",
    ]
