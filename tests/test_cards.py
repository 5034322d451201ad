"""Data cards: the shipped ones, their schema checks, and the paper's prompts verbatim."""

from __future__ import annotations

import pytest

from conftest import FOREIGN_CARD
from pipeline.data.cards import available_cards, load_card
from pipeline.errors import UserError

PAPER_PROMPTS = {
    "block_stack": ("Are the two blocks stacked? Respond with a single word: Yes or No.", "no"),
    "knife_put": ("Is the knife placed inside of the blue bowl without falling out? Respond with a single word: Yes or No.", "no"),
    "stacked_utensil_pick": ("Is the red spoon in the green plate? Respond with a single word: Yes or No.", "no"),
    "coffee_bean_pour": ("Is the coffee bean spilled on the table? Respond with a single word: Yes or No.", "yes"),
    "open_coffee_bag": ("Is the coffee bean spilled? Respond with a single word: Yes or No.", "yes"),
    "open_candy_bag": ("Does candy spill from an open bag? Respond with a single word: Yes or No.", "yes"),
}


def test_every_shipped_card_loads():
    names = available_cards()
    assert set(names) == {"naughty_dubins", *PAPER_PROMPTS}
    for name in names:
        card = load_card(name)
        assert card.name == name and card.body
        assert card.weights == {"robust": 1.0, "risky": 0.1}


@pytest.mark.parametrize("name", list(PAPER_PROMPTS))
def test_manipulation_cards_match_the_paper(name):
    card = load_card(name)
    prompt, answer = PAPER_PROMPTS[name]
    assert card.failure.critic == "vlm"
    assert card.failure.prompt == prompt and card.failure.failure_answer == answer
    assert list(card.cameras.values()) == ["exterior_1_left", "exterior_2_left", "wrist_left"]
    assert card.fps == 15 and card.world_model_fps == 5 and card.subsample == 3
    assert card.action_dim == 7 and card.failure.threshold == 0.0


def test_dubins_card():
    card = load_card("naughty_dubins")
    assert card.failure.critic == "safety_margin" and card.cameras == {"observation.image": "top"}
    assert card.action_dim == 1 and card.state_dim == 3 and card.fps == 20


@pytest.mark.reliability
@pytest.mark.parametrize(
    "edit, words",
    [
        (("fps: 10", "fsp: 10"), "unknown field 'fsp'"),
        (("  threshold: 0.0", "  treshold: 0.0"), "unknown field 'failure.treshold'"),
        (('  failure_answer: "no"\n', ""), "failure_answer"),
        (('  failure_answer: "no"', '  failure_answer: "maybe"'), "failure_answer"),
        (('  prompt: "Is the cube past the line? Respond with a single word: Yes or No."\n', ""), "failure.prompt"),
        (("  threshold: 0.0", "  threshold: high"), "must be a number"),
        (("  risky: 0.1", "  risky: -0.1"), "weights.risky"),
        (("  risky: 0.1", "  risky: abc"), "weights.risky"),
        (("action_dim: 2\n", ""), "required field 'action_dim'"),
        (("---\n\n#", "\n#"), "front matter"),
    ],
)
def test_bad_cards(edit, words, tmp_path):
    old, new = edit
    assert old in FOREIGN_CARD
    p = tmp_path / "card.md"
    p.write_text(FOREIGN_CARD.replace(old, new, 1))
    with pytest.raises(UserError) as e:
        load_card(str(p))
    assert words in str(e.value) and "\n" not in str(e.value)


@pytest.mark.reliability
def test_unknown_card_name_suggests():
    with pytest.raises(UserError, match="did you mean 'block_stack'"):
        load_card("block_stak")
    with pytest.raises(UserError, match="does not exist"):
        load_card("/nonexistent/card.md")
