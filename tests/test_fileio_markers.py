"""Marker-pair files: separators, comments, optional count line, errors with line numbers."""
import numpy as np
import pytest

from deformation_transfer.fileio import (FileFormatError, MissingFileError, check_markers,
                                         parse_markers, read_markers, write_markers)


def test_separators_comments_and_count(tmp_path):
    text = "\ufeff# header comment\n\n3   # three pairs\n0 10\n  1,11 # trailing\n2 ,\t12\n"
    m = parse_markers(text)
    assert m.dtype == np.int64 and m.tolist() == [[0, 10], [1, 11], [2, 12]]
    p = tmp_path / "m.txt"
    p.write_bytes(text.encode("utf-8").replace(b"\n", b"\r\n"))
    assert read_markers(p).tolist() == m.tolist()
    assert read_markers(str(p)).tolist() == m.tolist()


def test_without_count_and_single_line_text():
    assert parse_markers("5 6\n7 8").tolist() == [[5, 6], [7, 8]]
    assert parse_markers("5 6").tolist() == [[5, 6]]
    assert parse_markers("5,6 # one").tolist() == [[5, 6]]


def test_a_path_is_always_a_path(tmp_path, monkeypatch):
    """Issue 10 case 4: a missing file whose name looks like marker text is a missing file."""
    monkeypatch.chdir(tmp_path)
    for name in ("12 40", "5,6 # one", "3\n0 1\n1 2\n2 3"):
        with pytest.raises(MissingFileError, match="does not exist"):
            read_markers(name)
    (tmp_path / "12 40").write_text("7 8\n")           # an existing file of that name is read
    assert read_markers("12 40").tolist() == [[7, 8]]
    with pytest.raises(TypeError):
        read_markers(np.array([[1, 2]]))


def test_write_read_round_trip(tmp_path):
    m = np.array([[0, 3], [17, 2], [123456789, 0]])
    write_markers(tmp_path / "w.txt", m, comment="made by a test")
    text = (tmp_path / "w.txt").read_text()
    assert text.startswith("#") and "made by a test" in text
    assert np.array_equal(read_markers(tmp_path / "w.txt"), m)


@pytest.mark.parametrize("text, match", [
    ("3\n0 1\n2 3\n", r"line 1: the file declares 3 pair\(s\) but holds 2"),
    ("0 1\n2\n", r"line 2: expected two vertex indices"),
    ("0 1\n2 3 4\n", r"line 2: expected two vertex indices"),
    ("0 1\n-2 3\n", r"line 2: expected two non-negative integers"),
    ("0 1\n2.0 3\n", r"line 2: expected two non-negative integers"),
    ("# nothing\n\n", r"holds no marker pairs"),
    ("2\n1 1\n2 2\n3 3 # extra\n", r"declares 2 pair\(s\) but holds 3"),
    ("a b\n", r"line 1: expected two non-negative integers"),
])
def test_errors(text, match):
    with pytest.raises(FileFormatError, match=match) as info:
        parse_markers(text + "\n")
    assert "\n" not in str(info.value)


def test_range_checks_with_line_numbers(tmp_path):
    text = "0 1\n\n# c\n9 2\n"
    with pytest.raises(FileFormatError, match=r"line 4: source vertex 9 is out of range"):
        parse_markers(text, n_source=5, n_target=5)
    with pytest.raises(FileFormatError, match=r"line 1: target vertex 1 is out of range"):
        parse_markers(text, n_source=10, n_target=1)
    assert parse_markers(text, n_source=10, n_target=3).tolist() == [[0, 1], [9, 2]]
    with pytest.raises(FileFormatError, match=r"pair 1: target vertex 7"):
        check_markers(np.array([[0, 0], [1, 7]]), 3, 3)
    assert parse_markers("", allow_empty=True).shape == (0, 2)


def test_missing_file(tmp_path):
    with pytest.raises(MissingFileError, match="does not exist"):
        read_markers(tmp_path / "none.txt")
    with pytest.raises(MissingFileError, match="does not exist"):
        read_markers(str(tmp_path / "none.txt"))
