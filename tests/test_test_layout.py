"""The suite collects as one: pytest imports test files by basename (no packages), so two
files of the same name in different folders stop the whole run at collection."""

import collections
import pathlib


def test_no_two_test_files_share_a_basename():
    here = pathlib.Path(__file__).parent
    names = collections.Counter(p.name for p in here.rglob("test_*.py"))
    assert [n for n, k in names.items() if k > 1] == []
