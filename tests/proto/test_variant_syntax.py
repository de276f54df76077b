"""The variant selection syntax shared by the job spec, both command lines and the importer."""

import pytest

from nbvh.proto.variants import MAX_VARIANT_CHARS, VariantChoice, VariantSyntaxError, parse_variant, parse_variants


@pytest.mark.parametrize(
    "text, choice",
    [
        ("size=big", VariantChoice("size", "big")),
        ("modelingVariant=Stool-01", VariantChoice("modelingVariant", "Stool-01")),
        ("look=dark blue", VariantChoice("look", "dark blue")),  # variant names may hold spaces in USD
        ("/World/Car{color=red}", VariantChoice("color", "red", "/World/Car")),
        ("/A{KHR_materials_variants=night}", VariantChoice("KHR_materials_variants", "night", "/A")),
    ],
)
def test_both_forms_parse_and_print_back(text, choice):
    assert parse_variant(text) == choice
    assert str(choice) == text


@pytest.mark.parametrize(
    "text",
    ["size", "=big", "size=", "size= ", "a=b=c", "/{a=b}", "/A/{a=b}", "//A{a=b}", "A{a=b}", "/A{a=b", "/A{a=b}x"],
)
def test_malformed_selections_are_refused_with_the_expected_forms(text):
    with pytest.raises(VariantSyntaxError):
        parse_variant(text)


def test_limits():
    with pytest.raises(VariantSyntaxError, match="longer than"):
        parse_variant("a=" + "b" * MAX_VARIANT_CHARS)
    assert len(parse_variants(["a=b"] * 64)) == 64
    with pytest.raises(VariantSyntaxError, match="at most 64"):
        parse_variants(["a=b"] * 65)
