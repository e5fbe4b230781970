"""Frame statuses and marks are Enums that read as the words they replaced (outputs stay byte-identical)."""

import json

import pytest

from pow3rmap.pipeline import FRAME_MARKS, LOST, NO_GT, FrameMark, FrameStatus


@pytest.mark.parametrize("member, word", [*((s, s.value) for s in FrameStatus), *((m, m.value) for m in FrameMark)])
def test_a_member_reads_as_its_word(member, word):
    assert member == word and word == member
    assert str(member) == word and f"{member}" == word and "%s" % member == word and f"{member:>16}" == f"{word:>16}"
    assert json.dumps(member) == json.dumps(word)
    assert json.dumps({member: 1}) == json.dumps({word: 1})
    assert hash(member) == hash(word) and {word: 1}[member] == 1


def test_the_words_are_todays():
    assert [s.value for s in FrameStatus] == ["init", "tracked", "lost", "relocalised", "skipped", "no ground truth"]
    assert FRAME_MARKS == ("lost", "unverified", "disconnected")
    assert LOST is FrameStatus.LOST and NO_GT is FrameStatus.NO_GT
