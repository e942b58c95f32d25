"""label_map: detector class ids -> mesh labels, inline YAML or a YAML file."""
import pytest

from megapose_ros.label_map import map_label, parse_label_map


def test_inline_map_reads_ids_as_strings():
    m = parse_label_map('{"5": obj_000005, cup: mug, 7: obj_000007}')
    assert m == {"5": "obj_000005", "cup": "mug", "7": "obj_000007"}
    assert [map_label(m, c) for c in ("5", "cup", "7", "obj_000002")] == ["obj_000005", "mug", "obj_000007",
                                                                         "obj_000002"]


def test_file_map(tmp_path):
    path = tmp_path / "labels.yaml"
    path.write_text("# COCO ids of our detector\n41: mug\n'44': bottle_a\nbowl: obj_000013\n")
    assert parse_label_map(str(path)) == {"41": "mug", "44": "bottle_a", "bowl": "obj_000013"}
    assert parse_label_map(f"  {path}  ") == parse_label_map(str(path))


def test_empty_is_identity():
    assert parse_label_map("") == {} and parse_label_map("   ") == {}
    assert map_label({}, "mug") == "mug"


@pytest.mark.parametrize("text, match", [
    ("/no/such/labels.yaml", "neither an inline YAML map nor an existing file"),
    ("[mug, bowl]", "neither an inline YAML map"),
    ('{"5": }', "class id '5' has no mesh label"),
])
def test_bad_maps_are_refused(text, match):
    with pytest.raises(ValueError, match=match):
        parse_label_map(text)


def test_file_that_is_not_a_map(tmp_path):
    path = tmp_path / "list.yaml"
    path.write_text("- mug\n- bowl\n")
    with pytest.raises(ValueError, match="must be a map"):
        parse_label_map(str(path))
