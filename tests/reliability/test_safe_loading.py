"""No unsafe loading in wp_data/: a static check over every module (ast, not grep, so
aliases and keyword values are seen), proven able to fail on planted bad code, plus the
functions that check repo ids and split names before they become paths."""
from __future__ import annotations

import ast

import pytest

from reliability.common import REPO

PACKAGE = REPO / "wp_data"


def _dotted(node: ast.AST, aliases: dict[str, str]) -> str:
    parts = []
    while isinstance(node, ast.Attribute):
        parts.append(node.attr)
        node = node.value
    if isinstance(node, ast.Name):
        parts.append(aliases.get(node.id, node.id))
        return ".".join(reversed(parts))
    return ""


def _kw(call: ast.Call, name: str):
    for k in call.keywords:
        if k.arg == name:
            return k.value
    return None


def _is_const(node, value) -> bool:
    return isinstance(node, ast.Constant) and node.value is value


def unsafe_calls(source: str, filename: str = "<src>") -> list[str]:
    """Every unsafe deserialisation call in `source`, as 'file:line: what'."""
    tree = ast.parse(source, filename)
    aliases: dict[str, str] = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                aliases[a.asname or a.name.split(".")[0]] = a.name if a.asname else a.name.split(".")[0]
        elif isinstance(node, ast.ImportFrom) and node.module:
            for a in node.names:
                aliases[a.asname or a.name] = f"{node.module}.{a.name}"
    found = []
    for node in ast.walk(tree):
        if not isinstance(node, ast.Call):
            continue
        name = _dotted(node.func, aliases)
        where = f"{filename}:{node.lineno}"
        if name.split(".")[0] in ("pickle", "cPickle", "dill", "cloudpickle", "_pickle") and name.endswith(("load", "loads", "Unpickler")):
            found.append(f"{where}: {name} (pickle)")
        elif name in ("pandas.read_pickle", "pd.read_pickle", "joblib.load"):
            found.append(f"{where}: {name} (pickle)")
        elif name == "torch.load" and not _is_const(_kw(node, "weights_only"), True):
            found.append(f"{where}: torch.load without weights_only=True")
        elif name in ("yaml.unsafe_load", "yaml.full_load", "yaml.unsafe_load_all", "yaml.full_load_all"):
            found.append(f"{where}: {name}")
        elif name in ("yaml.load", "yaml.load_all"):
            loader = _kw(node, "Loader") or (node.args[1] if len(node.args) > 1 else None)
            if _dotted(loader, aliases) not in ("yaml.SafeLoader", "yaml.CSafeLoader") if loader is not None else True:
                found.append(f"{where}: {name} without SafeLoader")
        elif name in ("numpy.load", "np.load"):
            allow = _kw(node, "allow_pickle")
            if allow is not None and not _is_const(allow, False):
                found.append(f"{where}: np.load with allow_pickle={ast.unparse(allow)}")
    return found


PLANTED = """
import pickle, yaml, torch
import numpy as np
from pickle import loads as l
pickle.load(open("x", "rb"))
l(b"")
torch.load("m.pt")
torch.load("m.pt", weights_only=False)
yaml.load(text)
yaml.load(text, Loader=yaml.Loader)
yaml.unsafe_load(text)
np.load("a.npy", allow_pickle=True)
# these are fine:
torch.load("m.pt", weights_only=True)
yaml.safe_load(text)
yaml.load(text, Loader=yaml.SafeLoader)
np.load("a.npy")
np.load("a.npy", allow_pickle=False)
"""


def test_the_checker_finds_planted_unsafe_loads():
    found = unsafe_calls(PLANTED)
    assert len(found) == 8, found
    assert [int(f.split(":")[1]) for f in found] == [5, 6, 7, 8, 9, 10, 11, 12]


def test_no_unsafe_loading_in_wp_data():
    files = sorted(PACKAGE.rglob("*.py"))
    assert len(files) > 40
    found = [f for p in files for f in unsafe_calls(p.read_text(), str(p.relative_to(REPO)))]
    assert not found, "unsafe loading:\n" + "\n".join(found)


def test_yaml_loaders_refuse_python_tags(tmp_path):
    """The loaders really are safe: a python/object tag is an error, not code run."""
    from wp_data.core.errors import UserError
    from wp_data.pipeline.run import load_pipeline
    from wp_data.core.profile import load_profile
    from wp_data.train.recipe import load_recipe
    marker = tmp_path / "pwned"
    bad = tmp_path / "bad.yaml"
    bad.write_text(f"!!python/object/apply:os.system ['touch {marker}']\n")
    for loader in (load_profile, load_pipeline, load_recipe):
        with pytest.raises(UserError, match="cannot read"):
            loader(bad)
    assert not marker.exists()


# ---------------------------------------------------------------- names that become paths

BAD_NAMES = ["../escape", "a/../../b", "/abs/path", "..", "x/y", "a\\..\\b", "", "nul\x00byte"]


@pytest.mark.parametrize("split", BAD_NAMES)
def test_export_refuses_split_names_that_leave_the_folder(split, tmp_path):
    from wp_data.cache.worldpilot_npz import export_npz
    from wp_data.core.errors import UserError
    out = tmp_path / "a" / "b" / "out"
    out.mkdir(parents=True)
    with pytest.raises(UserError, match="split"):
        export_npz(tmp_path / "no_cache_needed", out, split)
    assert [p for p in tmp_path.rglob("*") if p.is_file()] == []


@pytest.mark.parametrize("split", BAD_NAMES)
def test_import_refuses_split_names_that_leave_the_folder(split, tmp_path):
    from wp_data.cache.worldpilot_npz import import_npz
    from wp_data.core.errors import UserError
    with pytest.raises(UserError, match="split"):
        import_npz(tmp_path, tmp_path / "cache", split)
    assert not (tmp_path / "cache").exists()


@pytest.mark.parametrize("repo_id", ["../../etc", "owner/../../x", "/abs/x", "owner/name/extra", "a b/c",
                                     "owner/", "owner/na..me"])
def test_hub_refuses_bad_repo_ids_before_any_path(repo_id, tmp_path):
    from wp_data.core.errors import UserError
    from wp_data.hub.transfer import plan_push, pull
    with pytest.raises(UserError, match="repo"):
        plan_push(tmp_path, repo_id)
    out = tmp_path / "pulled"
    with pytest.raises(UserError):
        pull(repo_id, out, cache_dir=tmp_path / "hf")
    assert not out.exists() and not (tmp_path / "hf").exists()


def test_good_names_pass():
    from wp_data.cache.worldpilot_npz import check_split_name
    from wp_data.hub.transfer import check_repo_id
    for s in ("libero_10_no_noops_1.0.0_lerobot", "train", "val-2"):
        assert check_split_name(s) == s
    for r in ("IPEC-COMMUNITY/libero_10_no_noops_1.0.0_lerobot", "me/cache.v2"):
        assert check_repo_id(r) == r


def test_a_300_character_split_is_a_clear_error_not_an_os_error(tmp_path, capsys):
    from wp_data.cli import main
    long = "s" * 300
    assert main(["cache", "export", str(tmp_path / "cache"), "--out", str(tmp_path / "out"), "--split", long]) == 2
    err = capsys.readouterr().err
    assert "300 characters; a split name has at most 200" in err and "File name too long" not in err, err
    assert main(["cache", "import", str(tmp_path), "--out", str(tmp_path / "c"), "--split", long]) == 2
    assert "300 characters" in capsys.readouterr().err


def test_export_refuses_to_write_through_a_symlinked_split_folder(tmp_path):
    from wp_data.cache.worldpilot_npz import export_npz
    from wp_data.core.errors import UserError
    elsewhere = tmp_path / "someone_elses"
    elsewhere.mkdir()
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "train").symlink_to(elsewhere)
    with pytest.raises(UserError, match="split folder is a symlink"):
        export_npz(tmp_path / "no_cache_needed", tmp_path / "out", "train")
    assert list(elsewhere.iterdir()) == []
