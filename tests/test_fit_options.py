"""One parser of the fit options (correspondence.options) and one frame-range rule (blender.frames):
the values every front end gets from the same text (no bpy)."""
import pytest

from deformation_transfer.blender.errors import BlenderInputError
from deformation_transfer.blender.frames import frame_numbers
from deformation_transfer.correspondence import (CorrespondenceError, FitSettings, parse_fit_settings,
                                                 parse_weights)


def test_weights_accept_commas_semicolons_and_blanks():
    assert parse_weights("0, 1,50") == (0.0, 1.0, 50.0)
    assert parse_weights(" 0;1 ; 50  500 ") == (0.0, 1.0, 50.0, 500.0)
    assert parse_weights("2e3") == (2000.0,)


@pytest.mark.parametrize("text", ["1,x", "", " , ;", "one"])
def test_bad_weights_name_the_option(text):
    with pytest.raises(CorrespondenceError, match="^--w-closest expects comma-separated numbers"):
        parse_weights(text)
    with pytest.raises(CorrespondenceError, match="^The closest-point schedule expects"):
        parse_weights(text, "The closest-point schedule")


def test_nothing_given_is_the_default_settings():
    assert parse_fit_settings() == FitSettings().validated()


def test_given_options_replace_the_defaults():
    fs = parse_fit_settings(fitted="TARGET", pair_threshold=0.1, w_smooth=2, w_identity=0.5,
                            w_closest="0, 10", max_normal_angle_deg=60.0, align=False, orient=0,
                            settle=False, backend="superlu")
    assert fs == FitSettings(w_smooth=2, w_identity=0.5, w_closest=(0.0, 10.0), pair_threshold=0.1,
                             fitted="target", max_normal_angle_deg=60.0, align=False, backend="superlu",
                             orient=False, settle=False)
    assert parse_fit_settings(w_closest=(1, 2)).w_closest == (1.0, 2.0)


@pytest.mark.parametrize("bad", [{"w_smooth": -1.0}, {"fitted": "both"}, {"w_closest": "0, inf"},
                                 {"w_smooth": 0.0, "w_identity": 0.0}, {"backend": "magic"}])
def test_bad_values_are_refused(bad):
    with pytest.raises(CorrespondenceError):
        parse_fit_settings(**bad)


def test_frame_numbers_take_the_scene_range_where_not_given():
    assert frame_numbers((1, 4)) == [1, 2, 3, 4]
    assert frame_numbers((1, 250), 3, 5) == [3, 4, 5]
    assert frame_numbers((1, 250), None, 2) == [1, 2]
    assert frame_numbers((10, 20), 18) == [18, 19, 20]
    assert frame_numbers((1, 1)) == [1]


def test_an_empty_frame_range_is_one_clear_error():
    with pytest.raises(BlenderInputError, match="^The frame range 5-4 is empty$"):
        frame_numbers((1, 250), 5, 4)
    with pytest.raises(BlenderInputError, match="^The frame range 300-250 is empty$"):
        frame_numbers((1, 250), 300)
