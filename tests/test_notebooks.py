"""Every notebook runs top to bottom with the installed package (they cannot rot)."""
import json
import re
from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

NOTEBOOKS = sorted((Path(__file__).resolve().parents[1] / "notebooks").glob("*.ipynb"))
#: The notebooks whose outputs and figures are checked for presentation (titles,
#: no raw float reprs, no stray return values).
PRESENTED = {"03_compliant_behaviour", "04_force_tracking", "05_c_library", "06_tendon_statics"}

#: Run after every code cell: note the cell of each figure without any title, close all.
_CHECK = '''
import matplotlib.pyplot as _plt
def _check_titles(cell):
    for n in _plt.get_fignums():
        fig = _plt.figure(n)
        titles = [ax.get_title() for ax in fig.axes] + [fig._suptitle.get_text() if fig._suptitle else ""]
        if not any(t.strip() for t in titles):
            _untitled.append(cell)
    _plt.close("all")
_untitled = []
'''
#: Float reprs that betray an unformatted number (1.1300000000000001, 0.30000000000000004).
_RAW_FLOAT = re.compile(r"\d\.\d*(0{6,}|9{6,})\d\b")


def test_notebooks_are_committed_without_outputs():
    assert len(NOTEBOOKS) >= 6
    for path in NOTEBOOKS:
        book = nbformat.read(path, as_version=4)
        for cell in book.cells:
            if cell.cell_type == "code":
                assert not cell.outputs and cell.execution_count is None, path.name


def _texts(cell):
    for o in cell.outputs:
        if o.output_type == "stream":
            yield o.text
        elif o.output_type in ("execute_result", "display_data"):
            yield o.get("data", {}).get("text/plain", "")


@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_runs(path, tmp_path):
    book = nbformat.read(path, as_version=4)
    checked = path.stem in PRESENTED
    if checked:  # figures stay open until the check after each cell
        cells = [nbformat.v4.new_code_cell("import matplotlib\nmatplotlib.use('agg')\n" + _CHECK)]
        for i, cell in enumerate(book.cells):
            cells.append(cell)
            if cell.cell_type == "code":
                cells.append(nbformat.v4.new_code_cell(f"_check_titles({i})"))
        cells.append(nbformat.v4.new_code_cell("print(json.dumps(_untitled))"
                                               .replace("json.dumps", "__import__('json').dumps")))
        book.cells = cells
    NotebookClient(book, timeout=300, kernel_name="python3",
                   resources={"metadata": {"path": str(tmp_path)}}).execute()
    errors = [o for c in book.cells if c.cell_type == "code" for o in c.outputs
              if o.output_type == "error"]
    assert not errors
    if not checked:
        return
    assert json.loads(book.cells[-1].outputs[0].text) == [], "figures without a title"
    for cell in book.cells[:-1]:
        if cell.cell_type != "code":
            continue
        for text in _texts(cell):
            assert "<matplotlib." not in text, (cell.source[:60], text[:80])
            assert not _RAW_FLOAT.search(text), (cell.source[:60], text[:200])
            assert "None s" not in text, (cell.source[:60], text[:200])
