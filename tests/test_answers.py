import pytest

from edgevr.answers import parse_action, parse_choice, parse_judge_score

OPTIONS = [
    "The person on the left is waiting patiently for their turn.",
    "The person on the left waves both arms urgently to get the robot's attention.",
    "The person on the left calmly raises one hand to get the robot's attention.",
    "The person on the left is busy with their phone while waiting for their turn.",
]


@pytest.mark.parametrize("reply, expected", [
    ("B", 1), ("b", 1), ("B)", 1), ("(b)", 1), ("B.", 1), ("**B**", 1), ("  C \n", 2), ("[D]", 3),
    ("Answer: C", 2), ("answer: c", 2), ("The answer is C.", 2), ("the correct option is (c).", 2),
    ("I think it's option D because the person is looking at a phone", 3),
    ("Choice A", 0), ("D because they are looking down", 3), ("A because they stand still", 0),
    ("I'd say B", 1), ("C) The person on the left calmly raises one hand", 2),
    ("Option A is wrong; the answer is B.", 1),
])
def test_letters(reply, expected):
    assert parse_choice(reply, OPTIONS) == expected


@pytest.mark.parametrize("reply, expected", [
    ("The person on the left calmly raises one hand to get the robot's attention.", 2),
    ("the person on the left CALMLY raises one hand to get the robots attention", 2),
    ("I believe the person on the left is busy with their phone while waiting for their turn", 3),
    ("A person on the left is waiting patiently for their turn", 0),
    ("waves both arms urgently", 1),
])
def test_option_text(reply, expected):
    assert parse_choice(reply, OPTIONS) == expected


def test_longest_option_text_wins_when_one_contains_another():
    options = ["waiting", "waiting for their phone call to end", "waving", "walking"]
    assert parse_choice("they are waiting for their phone call to end", options) == 1
    assert parse_choice("they are waiting", options) == 0


@pytest.mark.parametrize("reply", [
    "", "   ", "A or B", "B or C?", "either (A) or (C)", "E", "Answer: E", "(f)",
    "a person is waiting",  # the article, and no option says just that
    "the answer is a person",
    "The person on the left",  # common to every option
    "Either the person on the left is waiting patiently for their turn or the person on the left waves "
    "both arms urgently to get the robot's attention.",
    "I don't know",
])
def test_ambiguous_or_unparseable_gives_none(reply):
    assert parse_choice(reply, OPTIONS) is None


def test_letters_limited_to_number_of_options():
    assert parse_choice("C", ["yes", "no"]) is None
    assert parse_choice("B", ["yes", "no"]) == 1
    assert parse_choice("A", []) is None


@pytest.mark.parametrize("reply, expected", [
    ('{"action": "forward"}', "forward"),
    ('```json\n{"action": "left"}\n```', "left"),
    ("Sure! I will turn. {'action': 'RIGHT'} Hope that helps.", "right"),
    ('{"Action": "Stay"}', "stay"),
    ('I see the ball ahead.\n{"action" : "forward", "reason": "goal ahead"}', "forward"),
    ('{"action": forward}', "forward"),
])
def test_parse_action(reply, expected):
    assert parse_action(reply) == expected


@pytest.mark.parametrize("reply", [
    '{"action": "jump"}', '{"action": 3}', '{"act": "left"}', "forward", "", '{"action": "left"',
    '{"action": "turn_left"}',
])
def test_parse_action_rejects(reply):
    assert parse_action(reply) is None


@pytest.mark.parametrize("reply, expected", [
    ("Score: 4", 4), ("score:5", 5), ("4/5", 4), ("4 / 5", 4), ("**3**", 3), ("The score is 2.", 2),
    ("I'd rate this a 5 out of 5", 5), ("Rating: 1", 1), ("3", 3),
    ("The description misses 2 events. Score: 3", 3),
])
def test_parse_judge_score(reply, expected):
    assert parse_judge_score(reply) == expected


@pytest.mark.parametrize("reply", ["Score: 7", "6/5", "0/5", "Score: 0", "4.5/5", "4/10", "", "no idea",
                                   "It has 2 errors and 3 omissions"])
def test_parse_judge_score_rejects(reply):
    assert parse_judge_score(reply) is None
