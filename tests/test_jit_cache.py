"""numba's disk cache is dropped when a file a compiled module depends on changes."""
from __future__ import annotations

from pathlib import Path

from env.compiled.jit_cache import drop_stale, project_root


def _tree(tmp_path: Path) -> tuple[Path, Path, Path]:
    pkg = tmp_path / "pkg"
    (pkg / "__pycache__").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")  # a package: the project root is tmp_path
    module = pkg / "compiled.py"
    module.write_text("# compiled functions\n")
    dep = pkg / "kernel.py"
    dep.write_text("X = 1\n")
    return pkg, module, dep


def _cache_files(pkg: Path) -> list[Path]:
    files = [pkg / "__pycache__" / "compiled.f-10.py311.nbi",
             pkg / "__pycache__" / "compiled.f-10.py311.1.nbc"]
    for f in files:
        f.write_bytes(b"cached")
    return files


def test_the_cache_survives_until_a_dependency_changes(tmp_path):
    pkg, module, dep = _tree(tmp_path)
    other = pkg / "__pycache__" / "kernel.g-3.py311.nbi"  # another module's cache: untouched
    other.write_bytes(b"cached")
    files = _cache_files(pkg)
    drop_stale(str(module), ["pkg/kernel.py"])  # first sight: no digest yet, so dropped
    assert not any(f.exists() for f in files)
    files = _cache_files(pkg)                     # numba recompiles and writes them again
    assert drop_stale(str(module), ["pkg/kernel.py"]) is False
    assert all(f.exists() for f in files)
    dep.write_text("X = 2\n")                     # the dependency changed, the module not
    assert drop_stale(str(module), ["pkg/kernel.py"]) is True
    assert not any(f.exists() for f in files)
    assert other.exists()
    files = _cache_files(pkg)
    module.write_text("# compiled functions, edited\n")  # the module itself counts too
    assert drop_stale(str(module), ["pkg/kernel.py"]) is True


def test_a_read_only_or_missing_cache_directory_is_no_error(tmp_path):
    pkg, module, _ = _tree(tmp_path)
    (pkg / "__pycache__").rmdir()
    assert drop_stale(str(module), ["pkg/kernel.py"]) is False
    assert (pkg / "__pycache__" / "compiled.nbdeps").exists()


def test_the_project_root_is_above_the_outermost_package(tmp_path):
    nested = tmp_path / "top" / "inner"
    nested.mkdir(parents=True)
    (tmp_path / "top" / "__init__.py").write_text("")
    (nested / "__init__.py").write_text("")
    module = nested / "compiled.py"
    module.write_text("")
    assert project_root(module) == tmp_path


def test_every_compiled_module_names_its_dependencies_and_they_exist():
    from env.compiled.jit_cache import COMPILED_MODULES, compiled_dependencies
    from workers.launch.processes import COMPILED_ABOVE_THE_GAME

    root = Path(__file__).resolve().parents[1]
    for name in (*COMPILED_MODULES, *COMPILED_ABOVE_THE_GAME):
        path, depends_on = compiled_dependencies(name)
        assert path.exists() and depends_on
        assert all((root / d).is_file() for d in depends_on), (name, depends_on)
