"""The tutorial notebooks under ``notebooks/`` run from start to end and show what they promise.

Each notebook is executed once per test run with nbclient in a fresh kernel of this interpreter,
with the repository root as its working directory (as a user opening it from the repo would).
The notebooks end with a cell tagged ``summary`` whose value is a literal dict of the numbers
they computed; the tests check those numbers against the simulator's ground truth, so a notebook
that runs but shows nonsense fails too. The three kernels share a throwaway XLA compilation cache
so the simulator's and decoder's compiles are paid once per test run.
"""

from __future__ import annotations

import ast
import os
import re
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
pytest.importorskip("ipykernel")

pytestmark = pytest.mark.slow  # end to end: `make test-fast` leaves it out

REPO_ROOT = Path(__file__).resolve().parents[1]
NOTEBOOK_DIR = REPO_ROOT / "notebooks"
NOTEBOOKS = ("01_decode_a_session.ipynb", "02_look_at_footprints.ipynb", "03_relight_with_your_pattern.ipynb")
# A string literal that starts like an absolute path: "/...", "~/..." or "C:\\...".
ABSOLUTE_PATH = re.compile(r"""["'](?:/|~/|[A-Za-z]:\\\\)[^"']*""")
PROBE = "import sys\nprint('KERNEL_PREFIX=' + sys.prefix)"


def _spec_launches_this_python(name: str) -> bool:
    """Whether kernelspec ``name`` starts this interpreter: jupyter_client replaces an ``argv[0]``
    of ``python``/``python3``/``python3.X`` with ``sys.executable``; otherwise it must name it."""
    from jupyter_client.kernelspec import KernelSpecManager, NoSuchKernel

    try:
        exe = KernelSpecManager().get_kernel_spec(name).argv[0]
    except NoSuchKernel:
        return False
    major, minor = sys.version_info[:2]
    if exe in {"python", f"python{major}", f"python{major}.{minor}"}:
        return True
    return Path(exe).absolute() == Path(sys.executable).absolute()


@pytest.fixture(scope="module")
def kernel_name() -> str:
    """``python3`` when it launches this venv's interpreter, else a spec installed into the venv."""
    if _spec_launches_this_python("python3"):
        return "python3"
    name = "sssjax-venv"
    if not _spec_launches_this_python(name):
        subprocess.run(
            [
                sys.executable,
                "-m",
                "ipykernel",
                "install",
                "--sys-prefix",
                "--name",
                name,
                "--display-name",
                "sssjax (venv)",
            ],
            check=True,
            capture_output=True,
        )
    return name


@pytest.fixture(scope="module")
def executed(kernel_name, tmp_path_factory):
    """Run a notebook (once per module) and return the executed copy; the committed file is untouched."""
    cache = tmp_path_factory.mktemp("jax-cache")
    done: dict[str, Any] = {}
    with pytest.MonkeyPatch.context() as mp:
        # Kernels inherit the environment: a shared persistent compilation cache for all three.
        mp.setenv("JAX_COMPILATION_CACHE_DIR", str(cache))
        mp.setenv("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
        mp.setenv("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")
        # The notebooks write into tempfile.mkdtemp(): keep that inside pytest's own temp folders.
        mp.setenv("TMPDIR", str(tmp_path_factory.mktemp("notebook-tmp")))

        def run(name: str):
            if name not in done:
                nb = nbformat.read(NOTEBOOK_DIR / name, as_version=4)
                nb.cells.append(nbformat.v4.new_code_cell(PROBE))
                client = nbclient.NotebookClient(
                    nb, timeout=600, kernel_name=kernel_name, resources={"metadata": {"path": str(REPO_ROOT)}}
                )
                client.execute()
                done[name] = nb
            return done[name]

        yield run


def _outputs(nb) -> list[dict]:
    return [o for cell in nb.cells if cell.cell_type == "code" for o in cell.get("outputs", [])]


def _images(nb) -> int:
    return sum("image/png" in o.get("data", {}) for o in _outputs(nb))


def _errors(nb) -> list[str]:
    return [f"{o.get('ename')}: {o.get('evalue')}" for o in _outputs(nb) if o.get("output_type") == "error"]


def _summary(nb) -> dict[str, Any]:
    cells = [c for c in nb.cells if "summary" in c.metadata.get("tags", [])]
    assert len(cells) == 1, "a notebook has exactly one cell tagged 'summary'"
    results = [o for o in cells[0].outputs if o.get("output_type") == "execute_result"]
    assert results, "the summary cell displays its dict"
    return ast.literal_eval(results[0]["data"]["text/plain"])


def _kernel_prefix(nb) -> str:
    text = "".join(o.get("text", "") for o in nb.cells[-1].outputs if o.get("output_type") == "stream")
    assert "KERNEL_PREFIX=" in text, text
    return text.split("KERNEL_PREFIX=", 1)[1].strip()


@pytest.mark.parametrize("name", NOTEBOOKS)
def test_committed_notebooks_are_clean(name):
    """Committed notebooks are valid nbformat 4 with every output cleared, and name no machine path."""
    nb = nbformat.read(NOTEBOOK_DIR / name, as_version=4)
    nbformat.validate(nb)
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert code, "a notebook has code cells"
    for cell in code:
        assert cell.outputs == [] and cell.execution_count is None, f"{name}: outputs not cleared"
        found = ABSOLUTE_PATH.findall(cell.source)
        assert not found, f"{name}: names a machine path {found}"


def test_readme_lists_every_notebook():
    """Every notebook in the folder is one this file executes, and ``notebooks/README.md`` names each."""
    readme = (NOTEBOOK_DIR / "README.md").read_text()
    on_disk = sorted(p.name for p in NOTEBOOK_DIR.glob("*.ipynb"))
    assert on_disk == sorted(NOTEBOOKS)
    for name in on_disk:
        assert name in readme, f"README.md does not mention {name}"


def test_decode_notebook(executed):
    """Notebook 1 runs without errors in this venv's interpreter, draws its figures, and its decoded
    correspondence agrees with the simulator's to a fraction of a projector pixel over most of the view."""
    before = sorted(p.name for p in NOTEBOOK_DIR.iterdir())
    nb = executed(NOTEBOOKS[0])
    assert not _errors(nb)
    assert _kernel_prefix(nb) == sys.prefix
    assert _images(nb) >= 3  # frame, decode maps, error map
    s = _summary(nb)
    assert s["valid_fraction"] > 0.6
    assert s["object_fraction"] > 0.1
    assert s["median_error_px"] < 0.2
    assert {"correspondence.exr", "mask.png", "object_mask.png", "direct.exr", "global.exr"} <= set(s["files"])
    assert sorted(p.name for p in NOTEBOOK_DIR.iterdir()) == before, "the notebook wrote into the repository"


def test_footprints_notebook(executed):
    """Notebook 2 runs without errors, draws the tiles and energy maps, and its extracted targets carry
    the true footprints' energy (within 20% per channel) with a lower, blurred peak."""
    nb = executed(NOTEBOOKS[1])
    assert not _errors(nb)
    assert _kernel_prefix(nb) == sys.prefix
    assert _images(nb) >= 3  # dot frame, tiles, energy maps
    s = _summary(nb)
    assert s["tiles"] > 50 and s["k"] == 16
    for r in s["energy_ratio_rgb"]:
        assert 0.8 < r < 1.2, s
    for r in s["peak_ratio_rgb"]:
        assert r < 1.0, s


def test_relight_notebook(executed):
    """Notebook 3 runs without errors, trains its 30 steps, writes the relit user pattern (EXR + PNG)
    and the capture comparison, shows them, and relights the captured pattern better than chance."""
    before = sorted(os.listdir(REPO_ROOT / "experiments"))
    nb = executed(NOTEBOOKS[2])
    assert not _errors(nb)
    assert _kernel_prefix(nb) == sys.prefix
    assert _images(nb) >= 3  # pattern, relit side by side, comparison figure
    s = _summary(nb)
    assert s["train_steps"] == 30
    assert {"my_pattern.exr", "my_pattern.png", "red_white.exr", "red_white_compare.png", "relight.json"} <= set(
        s["outputs"]
    )
    assert s["relit_finite"] and s["relit_shape"][-1] == 3
    assert s["red_white_psnr"] > 15.0, s
    assert s["true_relit_mean"] > 0.0
    assert sorted(os.listdir(REPO_ROOT / "experiments")) == before, "the notebook wrote into the repository"
