"""Every notebook runs, in its smoke mode (SMOKE_TEST=1), as documentation that works, and every
figure it draws shows something.

Figures are checked in the kernel, after each cell, by a hook that the test runs as a first
cell: every open figure must have an axes, and every visible axes an artist with finite data (a
line through two distinct points or with markers, a scatter of at least one point, an image of
more than one value, a patch, a mesh); then the figures are closed, so that the next cell's are
its own. Pixels would not do: an empty axes still draws its frame and ticks.

A cell must leave a figure when it calls a plotting function at its top level (``plt.subplots``,
``ax.plot``, ``task.plot``, ... or a function an earlier cell defined that calls one), or when
it is tagged ``figure``.
"""

import ast
import json
import os
from pathlib import Path

import nbformat
import pytest
from IPython.core.inputtransformer2 import TransformerManager
from nbclient import NotebookClient

NOTEBOOKS = sorted((Path(__file__).parents[1] / "notebooks").glob("*.ipynb"))

#: Calls that draw (as ``x.name(...)``, or ``name(...)`` after ``from matplotlib.pyplot import name``);
#: not ``step``, which is also the learner's.
PLOTTING = frozenset(
    "plot scatter imshow matshow bar barh hist hist2d hexbin fill fill_between fill_betweenx contour "  # noqa: SIM905
    "contourf pcolor pcolormesh errorbar stem stairs boxplot violinplot semilogx semilogy loglog "
    "quiver streamplot pie subplots subplot_mosaic figure".split()
)

#: Runs first in the kernel: after every cell, describe the figures it left, then close them.
HOOK = r"""
import matplotlib.pyplot as _plt
import numpy as _np
from matplotlib.collections import Collection as _Collection, PathCollection as _PathCollection
from matplotlib.image import AxesImage as _AxesImage
from matplotlib.lines import Line2D as _Line2D
from matplotlib.patches import Patch as _Patch

_plt.switch_backend("Agg")
_FIGURE_REPORT = []


def _finite(values):
    # The rows of values (points, or one value a row) that are finite and not masked.
    values = _np.ma.filled(_np.ma.asarray(values, dtype=float), _np.nan)
    if values.size == 0:
        return values.reshape(0, 1)
    values = values.reshape(values.shape[0], -1) if values.ndim else values.reshape(1, 1)
    return values[_np.isfinite(values).all(axis=1)]


def _draws(artist):
    if not artist.get_visible():
        return False
    if isinstance(artist, _Line2D):
        points = _finite(artist.get_xydata())
        marker = artist.get_marker() not in (None, "", " ", "None", "none")
        line = artist.get_linestyle() not in ("", " ", "None", "none")
        return (marker and len(points) > 0) or (line and len(_np.unique(points, axis=0)) > 1)
    if isinstance(artist, _PathCollection):
        return len(_finite(artist.get_offsets())) > 0
    if isinstance(artist, _Collection):
        return any(len(_finite(path.vertices)) > 0 for path in artist.get_paths())
    if isinstance(artist, _AxesImage):
        image = artist.get_array()
        if image is None or image.size == 0:
            return False
        values = _finite(_np.ma.asarray(image, dtype=float).reshape(-1, 1))
        return len(values) > 1 and (image.ndim == 3 or float(values.max() - values.min()) > 0)
    if isinstance(artist, _Patch):
        corners = _finite(artist.get_verts())
        return len(corners) > 0 and bool((_np.ptp(corners, axis=0) > 0).all())
    return False


def _check_figures(result):
    figures, error = [], None
    try:
        for number in _plt.get_fignums():
            figure = _plt.figure(number)
            axes = [ax for ax in figure.axes if ax.get_visible()]
            empty = [
                ax.get_title() or f"axes {k}"
                for k, ax in enumerate(axes)
                if not any(_draws(a) for a in [*ax.lines, *ax.collections, *ax.images, *ax.patches])
            ]
            figures.append({"axes": len(axes), "empty": empty})
    except Exception as err:
        error = repr(err)
    finally:
        _plt.close("all")
    _FIGURE_REPORT.append({"source": result.info.raw_cell, "figures": figures, "error": error})


get_ipython().events.register("post_run_cell", _check_figures)
"""

REPORT = "import json as _json\nprint('FIGURE_REPORT', _json.dumps(_FIGURE_REPORT))"


def _calls_outside_definitions(node):
    for child in ast.iter_child_nodes(node):
        if isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef | ast.Lambda):
            continue
        if isinstance(child, ast.Call):
            yield child
        yield from _calls_outside_definitions(child)


def _plots(call, functions):
    func = call.func
    return (isinstance(func, ast.Attribute) and func.attr in PLOTTING) or (
        isinstance(func, ast.Name) and (func.id in PLOTTING or func.id in functions)
    )


def figure_cells(notebook):
    """Indices of the code cells that must leave a figure (see the module docstring)."""
    expected, functions = set(), set()
    transform = TransformerManager().transform_cell
    for index, cell in enumerate(notebook.cells):
        if cell.cell_type != "code":
            continue
        tree = ast.parse(transform(cell.source))
        for node in tree.body:
            if isinstance(node, ast.FunctionDef) and any(
                isinstance(n, ast.Call) and _plots(n, functions) for n in ast.walk(node)
            ):
                functions.add(node.name)
        if "figure" in cell.metadata.get("tags", []) or any(
            _plots(c, functions) for c in _calls_outside_definitions(tree)
        ):
            expected.add(index)
    return expected


def figure_problems(notebook, workdir):
    """Execute ``notebook`` with the hook; returns ``{cell index: [problem, ...]}``."""
    code = [i for i, cell in enumerate(notebook.cells) if cell.cell_type == "code"]
    expected = figure_cells(notebook)
    run = nbformat.v4.new_notebook(metadata=notebook.metadata)
    run.cells = [nbformat.v4.new_code_cell(HOOK), *notebook.cells, nbformat.v4.new_code_cell(REPORT)]
    NotebookClient(run, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(workdir)}}).execute()
    printed = "".join(o.get("text", "") for o in run.cells[-1].outputs if o.get("name") == "stdout")
    report = [entry for entry in json.loads(printed.split("FIGURE_REPORT ", 1)[1]) if entry["source"] != HOOK]
    assert [entry["source"] for entry in report] == [notebook.cells[i].source for i in code]
    problems = {}
    for index, entry in zip(code, report, strict=True):
        found = [f"the figure check failed: {entry['error']}"] if entry["error"] else []
        if index in expected and not entry["figures"]:
            found.append("draws no figure")
        for k, figure in enumerate(entry["figures"]):
            if figure["axes"] == 0:
                found.append(f"figure {k} has no axes")
            found.extend(f"figure {k}: {name} shows no data" for name in figure["empty"])
        if found:
            problems[index] = found
    return problems


@pytest.fixture
def smoke_env(monkeypatch):
    monkeypatch.setenv("SMOKE_TEST", "1")
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    monkeypatch.setenv("MPLBACKEND", "Agg")
    # Notebooks import the project from the repository root.
    root = str(Path(__file__).parents[1])
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([root, os.environ.get("PYTHONPATH", "")]))


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_runs_in_smoke_mode_and_its_figures_show_data(path, tmp_path, smoke_env):
    notebook = nbformat.read(path, as_version=4)
    assert figure_cells(notebook), "a notebook with no figure"
    problems = figure_problems(notebook, tmp_path)  # a cell that raises fails here
    assert not problems, problems


def test_an_empty_figure_fails(tmp_path, smoke_env):
    cells = {
        "import matplotlib.pyplot as plt\nimport numpy as np": None,
        "fig, ax = plt.subplots()\nax.plot([0, 1], [1, 2])": None,
        "fig, ax = plt.subplots()": "axes 0 shows no data",
        "fig, (a, b) = plt.subplots(1, 2)\na.plot([0, 1])\nb.set_title('right')": "right shows no data",
        "plt.plot([1.0], [2.0])": "shows no data",  # one point, no marker: nothing drawn
        "plt.plot([np.nan, np.nan])": "shows no data",
        "plt.plot([1.0], [2.0], 'o')": None,
        "plt.scatter([], [])": "shows no data",
        "if False:\n    plt.plot([0, 1])": "draws no figure",
        "def draw():\n    plt.figure().gca().scatter([0], [1])": None,
        "draw()": None,
        "x = 1  # tagged": "draws no figure",
        "plt.imshow(np.zeros((3, 3)))": "shows no data",  # one colour
        "plt.imshow(np.arange(9.0).reshape(3, 3))\nplt.colorbar()": None,
        "plt.bar([0, 1], [1, 2])": None,
        "plt.figure()": "figure 0 has no axes",
        "class Learner:\n    def step(self):\n        pass\n\n\nLearner().step()": None,
    }
    notebook = nbformat.v4.new_notebook()
    notebook.cells = [nbformat.v4.new_code_cell(source) for source in cells]
    notebook.cells[list(cells).index("x = 1  # tagged")].metadata["tags"] = ["figure"]
    problems = figure_problems(notebook, tmp_path)
    for index, want in enumerate(cells.values()):
        if want is None:
            assert index not in problems, (index, problems.get(index))
        else:
            assert any(want in problem for problem in problems.get(index, [])), (index, want, problems.get(index))


def test_there_are_notebooks_to_run():
    assert NOTEBOOKS or pytest.skip("no notebooks yet")
