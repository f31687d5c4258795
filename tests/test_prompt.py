"""The batched Evo-Depth prompt: verified token layout, split == joint tokenization,
padding, errors."""

import numpy as np
import pytest

from evojax.data.prompt import PromptBuilder, image_block, prompt_text
from evojax.data.tokenizer import IMG_CONTEXT_ID, IMG_END_ID, IMG_START_ID, PAD_ID, load_tokenizer

INSTRUCTIONS = [
    "Pick up the red block and place it in the top drawer.",
    "  put the bowl on the plate  ",
    "\topen the microwave\n",
    "(1) grasp the handle; (2) pull it 10 cm",
    "'s weird start: turn the knob",
    "123 go",
    "!!! push the button",
    "move\nthen\n\nstop",
    "mettez la tasse à café sur l'étagère",
    "把红色的杯子放到盘子上",
    "stack 🍎 on 📦",
    "e\u0301tage",  # NFC-composed by the tokenizer
]


@pytest.fixture(scope="module")
def tok():
    return load_tokenizer()


@pytest.fixture(scope="module")
def builder(tok):
    return PromptBuilder(tok)


def _joint(tok, instruction, num_views=3, tokens_per_image=256, max_length=1024):
    """The reference: the whole string tokenized at once, right-truncated and right-padded."""
    ids = tok.encode(
        prompt_text(instruction, num_views, tokens_per_image), add_special_tokens=False
    ).ids
    ids = ids[:max_length]
    out = np.full(max_length, PAD_ID, np.int32)
    out[: len(ids)] = ids
    return out, len(ids)


def test_layout_for_three_views(tok, builder):
    out = builder.encode(["pick up the cup"])
    row, mask = out["input_ids"][0], out["attention_mask"][0]
    assert out["input_ids"].dtype == np.int32 and out["attention_mask"].dtype == bool
    assert out["input_ids"].shape == out["attention_mask"].shape == (1, 1024)
    assert builder.prefix_length == 791 and builder.max_instruction_tokens == 232

    def text(a, b):
        return [tok.id_to_token(int(i)) for i in row[a:b]]

    assert text(0, 5) == ["Image", "-", "1", ":", "Ġ"]
    for start, k in ((5, 1), (269, 2), (533, 3)):
        assert row[start] == IMG_START_ID
        assert np.all(row[start + 1 : start + 257] == IMG_CONTEXT_ID)
        assert row[start + 257] == IMG_END_ID
        if k > 1:
            assert text(start - 6, start) == ["Ċ", "Image", "-", str(k), ":", "Ġ"]
    assert text(791, 792) == ["Ċ"]
    n = 792 + len(tok.encode("pick up the cup", add_special_tokens=False).ids)
    assert tok.decode(row[792:n].tolist()) == "pick up the cup"
    assert np.all(row[n:] == PAD_ID)
    assert mask[:n].all() and not mask[n:].any()
    np.testing.assert_array_equal(
        builder.image_context_positions,
        np.stack([np.arange(6, 262), np.arange(270, 526), np.arange(534, 790)]),
    )


@pytest.mark.parametrize(
    "num_views,tokens_per_image,max_length", [(3, 256, 1024), (2, 4, 64), (1, 1, 40)]
)
def test_split_tokenization_equals_joint(tok, num_views, tokens_per_image, max_length):
    builder = PromptBuilder(tok, num_views, tokens_per_image, max_length)
    instructions = INSTRUCTIONS if max_length == 1024 else [s for s in INSTRUCTIONS if len(s) < 30]
    out = builder.encode(instructions)
    for b, s in enumerate(instructions):
        ref, n = _joint(tok, s, num_views, tokens_per_image, max_length)
        np.testing.assert_array_equal(out["input_ids"][b], ref, err_msg=repr(s))
        assert out["attention_mask"][b].sum() == n
    expected_prefix = tok.encode(
        prompt_text("x", num_views, tokens_per_image)[:-2], add_special_tokens=False
    ).ids
    np.testing.assert_array_equal(builder.prefix_ids, expected_prefix)
    assert not builder.prefix_ids.flags.writeable


def test_long_instruction_is_truncated_with_warning(tok, builder):
    long = " ".join(f"step{i} move the arm" for i in range(200))
    with pytest.warns(UserWarning, match="truncated to 232 tokens"):
        out = builder.encode(["short one", long])
    ref, n = _joint(tok, long)
    assert n == 1024
    np.testing.assert_array_equal(out["input_ids"][1], ref)
    assert out["attention_mask"][1].all()
    np.testing.assert_array_equal(out["input_ids"][0], _joint(tok, "short one")[0])


def test_image_masks_hide_only_context_tokens(builder):
    plain = builder.encode(["a", "b"])
    masked = builder.encode(
        ["a", "b"], image_masks=np.array([[True, False, True], [False, False, True]])
    )
    np.testing.assert_array_equal(plain["input_ids"], masked["input_ids"])
    diff = plain["attention_mask"] & ~masked["attention_mask"]
    assert np.flatnonzero(diff[0]).tolist() == list(range(270, 526))
    assert np.flatnonzero(diff[1]).tolist() == list(range(6, 262)) + list(range(270, 526))
    assert not (masked["attention_mask"] & ~plain["attention_mask"]).any()
    with pytest.raises(ValueError, match="image_masks"):
        builder.encode(["a"], image_masks=np.ones((1, 2), bool))


def test_empty_instruction_is_the_reference_prompt(tok, builder):
    """The reference tokenizes a sample without a task as the prefix + "\\n" + "" (no error); strict
    mode raises."""
    enc = builder.encode(["", " \n\t ", "go"])
    for b in (0, 1):
        np.testing.assert_array_equal(enc["input_ids"][b], _joint(tok, "")[0])
        assert enc["attention_mask"][b].sum() == builder.prefix_length + 1
    strict = PromptBuilder(tok, strict=True)
    for bad, match in (
        ([""], r"instructions\[0\]: empty"),
        (["ok", " \n\t "], r"instructions\[1\]: empty"),
    ):
        with pytest.raises(ValueError, match=match):
            strict.encode(bad)


def test_bad_instructions_raise(builder):
    for bad, match in (
        ("a string", "sequence of str"),
        ([], "non-empty"),
        ([3], r"instructions\[0\]: expected str"),
        (["look at <img> here"], "reserved image token"),
        (["x<IMG_CONTEXT>"], "reserved image token"),
    ):
        with pytest.raises(ValueError, match=match):
            builder.encode(bad)


def test_bad_construction_raises(tok):
    with pytest.raises(ValueError, match="max_length"):
        PromptBuilder(tok, num_views=4)  # 4 x 258 image tokens do not fit 1024
    with pytest.raises(ValueError, match="max_length"):
        PromptBuilder(tok, num_views=3, max_length=791)
    PromptBuilder(tok, num_views=3, max_length=792)  # room for the "\n" only
    for kwargs, name in (
        ({"num_views": 0}, "num_views"),
        ({"tokens_per_image": -1}, "tokens_per_image"),
        ({"max_length": 1.5}, "max_length"),
    ):
        with pytest.raises(ValueError, match=name):
            PromptBuilder(tok, **kwargs)
    with pytest.raises(ValueError, match="tokenizer"):
        PromptBuilder("not a tokenizer")
    padded = load_tokenizer()
    padded.enable_padding(length=8)
    with pytest.raises(ValueError, match="padding"):
        PromptBuilder(padded)


def test_image_block():
    assert image_block(2) == "<img><IMG_CONTEXT><IMG_CONTEXT></img>"
    assert (
        prompt_text("  go  ", 2, 1)
        == "Image-1: <img><IMG_CONTEXT></img>\nImage-2: <img><IMG_CONTEXT></img>\ngo"
    )
