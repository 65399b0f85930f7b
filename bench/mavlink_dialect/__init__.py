"""The bench's MAVLink dialect (``emass_esc.xml``): common.xml plus ESC_INFO, ESC_STATUS and ESC telemetry.

The Python module is generated with pymavlink's own generator (mavgen) the first time it is needed and cached
under ``$EMASS_CACHE_DIR`` (default ``~/.cache/emass``) in a directory named after a hash of the XML files and
the pymavlink version, so a changed XML or an upgraded pymavlink regenerates it. Generation takes about 0.3 s.
The generated code is not checked in: it is 1.7 MB of pymavlink's templates and is reproducible from the XML.

By hand::

    python -m emass.bench.mavlink_dialect --out DIR     # writes DIR/emass_esc.py
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import importlib.util
import io
import os
import shutil
import sys
import tempfile
import threading
from pathlib import Path
from types import ModuleType

from emass.protocol.errors import EmassError

DIALECT_NAME = "emass_esc"
DIALECT_XML = Path(__file__).with_name(f"{DIALECT_NAME}.xml")
# The files common.xml pulls in (mavgen resolves <include> relative to the including file).
_INCLUDED_XML = ("common.xml", "standard.xml", "minimal.xml")
_lock = threading.Lock()


class DialectError(EmassError, RuntimeError):
    """The dialect could not be generated or imported (names the file and the generator's complaint)."""


def _pymavlink_xml_dir() -> Path:
    import pymavlink

    return Path(pymavlink.__file__).parent / "dialects" / "v20"


def _cache_key() -> str:
    import pymavlink.generator.mavgen as mavgen

    h = hashlib.sha256()
    h.update(DIALECT_XML.read_bytes())
    for name in _INCLUDED_XML:
        h.update((_pymavlink_xml_dir() / name).read_bytes())
    h.update(getattr(mavgen, "__version__", "").encode())
    h.update(Path(mavgen.__file__).read_bytes())
    return h.hexdigest()[:16]


def cache_dir() -> Path:
    root = os.environ.get("EMASS_CACHE_DIR") or os.path.join(os.path.expanduser("~"), ".cache", "emass")
    return Path(root) / "mavlink" / _cache_key()


def generate(out_dir: Path) -> Path:
    """Run mavgen on the dialect XML; write ``out_dir/emass_esc.py`` atomically and return its path."""
    from pymavlink.generator import mavgen, mavparse

    out_dir.mkdir(parents=True, exist_ok=True)
    target = out_dir / f"{DIALECT_NAME}.py"
    with tempfile.TemporaryDirectory(prefix="emass-mavgen-") as tmp:
        tmp_path = Path(tmp)
        shutil.copy(DIALECT_XML, tmp_path / DIALECT_XML.name)
        for name in _INCLUDED_XML:
            src = _pymavlink_xml_dir() / name
            if not src.is_file():
                raise DialectError(f"pymavlink has no {src} (needed by {DIALECT_XML.name}'s <include>)")
            shutil.copy(src, tmp_path / name)
        opts = mavgen.Opts(str(tmp_path / f"{DIALECT_NAME}.py"), wire_protocol=mavparse.PROTOCOL_2_0,
                           language="Python3", validate=True)
        chatter = io.StringIO()  # mavgen prints its progress; keep it for the error message only
        try:
            with contextlib.redirect_stdout(chatter):
                ok = mavgen.mavgen(opts, [str(tmp_path / DIALECT_XML.name)])
        except Exception as exc:  # mavgen raises bare Exceptions / lxml errors naming the bad line
            raise DialectError(f"mavgen failed on {DIALECT_XML}: {exc}\n{chatter.getvalue()}") from exc
        if ok is False:
            raise DialectError(f"mavgen rejected {DIALECT_XML}:\n{chatter.getvalue()}")
        # rename is atomic on one file system: concurrent processes never import a half-written module
        fd, partial = tempfile.mkstemp(dir=out_dir, suffix=".py.part")
        os.close(fd)
        shutil.copy(tmp_path / f"{DIALECT_NAME}.py", partial)
        os.replace(partial, target)
    return target


def load_dialect() -> ModuleType:
    """Import the generated dialect (generating it if needed) and register it with pymavlink.

    After this, ``mavutil.mavlink_connection(..., dialect="emass_esc")`` uses it: it is installed in
    ``sys.modules`` as ``pymavlink.dialects.v20.emass_esc``, where mavutil's ``set_dialect`` looks.
    """
    modname = f"pymavlink.dialects.v20.{DIALECT_NAME}"
    with _lock:
        if modname in sys.modules:
            return sys.modules[modname]
        path = cache_dir() / f"{DIALECT_NAME}.py"
        if not path.is_file():
            try:
                generate(path.parent)
            except OSError:
                # an unwritable cache (read-only home): generate into a private temporary directory
                path = generate(Path(tempfile.mkdtemp(prefix="emass-mavlink-dialect-")))
        spec = importlib.util.spec_from_file_location(modname, path)
        if spec is None or spec.loader is None:
            raise DialectError(f"cannot import the generated dialect {path}")
        module = importlib.util.module_from_spec(spec)
        sys.modules[modname] = module
        try:
            spec.loader.exec_module(module)
        except Exception as exc:
            del sys.modules[modname]
            raise DialectError(f"the generated dialect {path} does not import: {exc}") from exc
        import pymavlink.dialects.v20 as v20

        setattr(v20, DIALECT_NAME, module)
        return module


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Generate the E-MASS MAVLink dialect module with mavgen.")
    parser.add_argument("--out", type=Path, default=None, help="output directory (default: the cache)")
    args = parser.parse_args(argv)
    path = generate(args.out if args.out is not None else cache_dir())
    print(path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
