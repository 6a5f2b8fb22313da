
# retinject: source-checkout mapping (rename_toplevel.py)
# The wheel installs rt/, drivers/, tools/ and models/ inside this package (pyproject's package-dir mapping).
# In a source checkout they sit beside it: let the package's __path__ reach them there too, so that running
# from the checkout (or with PYTHONPATH pointing at it) needs no install. An installed wheel skips this.
def _checkout_path() -> None:
    from pathlib import Path as _Path

    here = _Path(__file__).resolve().parent
    top = here.parent
    if not (here / "rt").is_dir() and (top / "rt" / "__init__.py").is_file() and (top / "pyproject.toml").is_file():
        if str(top) not in __path__:
            __path__.append(str(top))


_checkout_path()
del _checkout_path
