"""The open-loop metrics against hand-computed values (training/eval/metrics.py, score.py,
predictions.py, wordnet.py)."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from proto import Action
from training.eval import metrics
from training.eval.predictions import EvalInputError, Prediction, parse_predictions

EB, EW, N = Action.EMERGENCY_BRAKING, Action.EARLY_WARNING, Action.NORMAL


# ---- braking counts ----------------------------------------------------------------------


def test_precision_recall_from_the_probability_at_the_threshold() -> None:
    labels = [EB, EB, EW, N, EB]
    probs = [0.9, 0.4, 0.6, 0.1, 0.5]
    # >= 0.5 triggers samples 0, 2, 4: TP = {0, 4}, FP = {2}, FN = {1}, TN = {3}
    c = metrics.braking_from_probability(labels, probs, 0.5)
    assert (c.tp, c.fp, c.fn, c.tn) == (2, 1, 1, 1)
    assert c.precision == pytest.approx(2 / 3) and c.recall == pytest.approx(2 / 3)
    assert c.f1 == pytest.approx(2 / 3)
    # at 0.55 sample 4 (p = 0.5) no longer triggers: TP = {0}, FP = {2}, FN = {1, 4}
    c = metrics.braking_from_probability(labels, probs, 0.55)
    assert (c.tp, c.fp, c.fn, c.tn) == (1, 1, 2, 1)
    assert c.precision == 0.5 and c.recall == pytest.approx(1 / 3)


def test_early_warning_is_a_negative_and_undefined_rates_are_none() -> None:
    c = metrics.braking_from_probability([EW, N, EW], [0.0, 0.2, 0.1])
    assert (c.tp, c.fp, c.fn, c.tn) == (0, 0, 0, 3)
    assert c.precision is None and c.recall is None and c.f1 is None
    c = metrics.braking_from_probability([EB, N], [0.0, 0.0])  # never brakes
    assert c.precision is None and c.recall == 0.0
    assert c.to_dict()["n"] == 2


def test_the_papers_brak_rule_and_the_meta_action_rule() -> None:
    normal_says_braking = "Normal. The road ahead is safe and no braking is needed. <AEB>"
    warning_says_brake = "Early warning. The van may cut in; stay alert and prepare to brake."
    emergency = "Emergency braking. The car ahead is stopped. <AEB>"
    assert metrics.brak_rule(emergency) and metrics.meta_action_rule(emergency)
    # the paper's substring rule counts these as braking; the meta-action does not
    assert metrics.brak_rule(normal_says_braking) and not metrics.meta_action_rule(
        normal_says_braking)
    assert metrics.brak_rule(warning_says_brake) and not metrics.meta_action_rule(
        warning_says_brake)
    assert not metrics.brak_rule("Brake now!")  # case-sensitive, as the paper's code
    assert not metrics.meta_action_rule("stop the car")

    labels = [EB, N, EW, EB]
    answers = [emergency, normal_says_braking, warning_says_brake, "Normal. Keep driving."]
    brak = metrics.braking_from_answers(labels, answers, "brak")
    assert (brak.tp, brak.fp, brak.fn, brak.tn) == (1, 2, 1, 0)
    meta = metrics.braking_from_answers(labels, answers, "meta_action")
    assert (meta.tp, meta.fp, meta.fn, meta.tn) == (1, 0, 1, 2)


def test_confusion_matrix_with_an_unparsed_column() -> None:
    labels = [EB, EB, N, EW, EW]
    answers = ["Emergency braking. x", "gibberish", "Normal. y", "Emergency braking. z", None]
    m = metrics.confusion_matrix(labels, answers)
    assert m == {
        "normal": {"normal": 1, "early_warning": 0, "emergency_braking": 0, "unparsed": 0},
        "early_warning": {"normal": 0, "early_warning": 0, "emergency_braking": 1,
                          "unparsed": 1},
        "emergency_braking": {"normal": 0, "early_warning": 0, "emergency_braking": 1,
                              "unparsed": 1},
    }


# ---- PR curve, AP, calibration -----------------------------------------------------------


def test_pr_curve_and_average_precision_by_hand() -> None:
    truth = [True, False, True, False]
    scores = [0.9, 0.8, 0.7, 0.1]
    curve = metrics.pr_curve(truth, scores)
    assert curve == [(0.9, 1.0, 0.5), (0.8, 0.5, 0.5), (0.7, pytest.approx(2 / 3), 1.0),
                     (0.1, 0.5, 1.0)]
    # AP = 0.5 * 1 + 0 * 0.5 + 0.5 * 2/3 + 0 * 0.5
    assert metrics.average_precision(truth, scores) == pytest.approx(0.5 + 1 / 3)


def test_tied_scores_share_one_threshold_and_no_positives_gives_none() -> None:
    curve = metrics.pr_curve([True, False, True], [0.5, 0.5, 0.2])
    assert curve == [(0.5, 0.5, 0.5), (0.2, pytest.approx(2 / 3), 1.0)]
    assert metrics.average_precision([True, False, True], [0.5, 0.5, 0.2]) == pytest.approx(
        0.5 * 0.5 + 0.5 * 2 / 3)
    assert metrics.average_precision([False, False], [0.3, 0.9]) is None


def test_expected_calibration_error_by_hand() -> None:
    truth = [False, True, True, False]
    probs = [0.05, 0.15, 0.95, 0.85]
    # one sample per bin: |0.05 - 0| + |0.15 - 1| + |0.95 - 1| + |0.85 - 0|, over 4
    assert metrics.expected_calibration_error(truth, probs) == pytest.approx(0.45)
    table = metrics.reliability_table(truth, probs)
    assert len(table) == 10 and [r["n"] for r in table] == [1, 1, 0, 0, 0, 0, 0, 0, 1, 1]
    assert table[1]["positive_rate"] == 1.0 and table[2]["mean_probability"] is None
    # shared bin [0.6, 0.7): mean 0.645, fraction positive 0.5; 1.0 falls in the last bin
    assert metrics.expected_calibration_error([True, False, True], [0.6, 0.69, 1.0]) == (
        pytest.approx((2 * abs(0.645 - 0.5) + 0.0) / 3))
    assert metrics.reliability_table([True], [1.0])[9]["n"] == 1
    assert metrics.expected_calibration_error([], []) is None


# ---- text --------------------------------------------------------------------------------


def test_bleu4_by_hand() -> None:
    ref = "a b c d e"
    # n-gram precisions 5/6, 4/5, 3/4, 2/3; no brevity penalty: (1/3) ** (1/4)
    assert metrics.bleu4(ref, "a b c d e f") == pytest.approx((1 / 3) ** 0.25)
    assert metrics.bleu4(ref, ref) == 1.0
    # no 3- or 4-gram match: method4 replaces p_n = 0 by 1 / (2^k * 5 / ln(len)) / count,
    # k = 1, 2 for the 3- and 4-grams of the 5-token answer
    hyp = "a b x d e"
    p = [4 / 5, 2 / 4, math.log(5) / (2 * 5) / 3, math.log(5) / (4 * 5) / 2]
    assert metrics.bleu4(ref, hyp) == pytest.approx(math.exp(sum(map(math.log, p)) / 4))
    assert metrics.bleu4(ref, "") == 0.0


def test_rouge_l_by_hand() -> None:
    # LCS "the cat on mat" = 4: P = 4/5, R = 4/6, F = 2PR / (P + R) = 8/11
    assert metrics.rouge_l("the cat sat on the mat", "the cat on a mat") == pytest.approx(8 / 11)
    # the stemmer makes "cars" match "car"; `<AEB>` is a token like any other
    assert metrics.rouge_l("the car <AEB>", "the cars <AEB>") == pytest.approx(1.0)
    assert metrics.rouge_l("abc", "") == 0.0


@pytest.fixture(scope="module")
def wordnet():
    from training.eval.wordnet import ensure_wordnet, wordnet_reader

    status = ensure_wordnet()
    if not status.available:
        pytest.skip(f"METEOR needs WordNet: {status.reason}")
    return wordnet_reader()


def test_meteor_by_hand_and_through_wordnet_synonyms(wordnet) -> None:
    # all 4 unigrams match in one chunk: F = 1, penalty 0.5 * (1/4)^3
    assert metrics.meteor("the car is stopped", "the car is stopped", wordnet) == (
        pytest.approx(1 - 0.5 / 64))
    # "auto" matches "car" only through a WordNet synset: 3 matches in one chunk
    assert metrics.meteor("the car stopped", "the auto stopped", wordnet) == pytest.approx(
        1 - 0.5 / 27)
    # NLTK's own doctest value
    ref = "It is a guide to action that ensures that the military will forever heed Party commands"
    hyp = ("It is a guide to action which ensures that the military always obeys the commands "
           "of the party")
    assert round(metrics.meteor(ref, hyp, wordnet), 4) == 0.6944


def test_text_scores_average_and_leave_meteor_out_without_wordnet() -> None:
    pairs = [("a b c d e", "a b c d e"), ("a b c d e", "a b c d e f")]
    out = metrics.text_scores(pairs, wordnet=None)
    assert out["n"] == 2 and out["meteor"] is None
    assert out["bleu4"] == pytest.approx((1 + (1 / 3) ** 0.25) / 2)
    assert out["rougeL"] == pytest.approx((1 + 10 / 11) / 2)  # LCS 5: P 5/6, R 1
    assert metrics.text_scores([]) == {"n": 0, "bleu4": None, "meteor": None, "rougeL": None}


# ---- WordNet layout ----------------------------------------------------------------------


def test_lexnames_is_the_45_lexicographer_files() -> None:
    from training.eval.wordnet import lexnames_text

    lines = [line.split("\t") for line in lexnames_text().splitlines()]
    assert len(lines) == 45
    assert [int(n) for n, _, _ in lines] == list(range(45))
    assert lines[0] == ["00", "adj.all", "3"] and lines[3] == ["03", "noun.Tops", "1"]
    assert lines[29] == ["29", "verb.body", "2"] and lines[44] == ["44", "adj.ppl", "3"]


def test_layout_copies_the_dict_files_and_names_a_missing_one(tmp_path: Path) -> None:
    from training.eval.wordnet import REQUIRED_FILES, layout_wordnet

    source = tmp_path / "dict"
    source.mkdir()
    for name in REQUIRED_FILES[:-1]:
        (source / name).write_text(name)
    with pytest.raises(FileNotFoundError, match=REQUIRED_FILES[-1]):
        layout_wordnet(tmp_path / "nltk_data", source)
    (source / REQUIRED_FILES[-1]).write_text("x")
    target = layout_wordnet(tmp_path / "nltk_data", source)
    assert target == tmp_path / "nltk_data" / "corpora" / "wordnet"
    data_adj = target / "data.adj"
    # NLTK refuses symlinks out of its folder and hard links: plain private copies
    assert not data_adj.is_symlink() and data_adj.stat().st_nlink == 1
    assert data_adj.read_text() == "data.adj" and (target / "lexnames").is_file()
    assert layout_wordnet(tmp_path / "nltk_data", source) == target  # idempotent


def test_wordnet_absent_is_reported_with_the_fix(tmp_path: Path, monkeypatch) -> None:
    import nltk

    from training.eval import wordnet as wn

    monkeypatch.setattr(wn, "_FOUND", None)
    monkeypatch.setattr(nltk.data, "path", [str(tmp_path / "elsewhere")])
    monkeypatch.setenv("DUAL_AEB_NLTK_DATA", str(tmp_path / "nltk_data"))
    monkeypatch.setenv("DUAL_AEB_WORDNET_DIR", str(tmp_path / "no-dict"))
    status = wn.ensure_wordnet()
    assert not status.available
    assert "wordnet-base wordnet-sense-index" in status.reason
    assert wn.wordnet_reader() is None


# ---- predictions format ------------------------------------------------------------------


def test_predictions_validate_with_errors_naming_item_and_field() -> None:
    ok = parse_predictions([{"id": "a", "answers": {"decision": "Normal."}},
                            {"id": "b", "brake_probability": 0.25}])
    assert ok[0].answer("decision") == "Normal." and ok[0].brake_probability is None
    assert ok[1].answer("scenario") is None and ok[1].brake_probability == 0.25
    with pytest.raises(EvalInputError, match="expected a JSON array"):
        parse_predictions({"id": "a"})
    with pytest.raises(EvalInputError, match=r"item 1 \(id 'b'\): brake_probability"):
        parse_predictions([{"id": "a"}, {"id": "b", "brake_probability": 1.5}])
    with pytest.raises(EvalInputError, match="answers.decison"):
        parse_predictions([{"id": "a", "answers": {"decison": "Normal."}}])
    with pytest.raises(EvalInputError, match="'a' appears twice"):
        parse_predictions([{"id": "a"}, {"id": "a"}])
    assert isinstance(ok[0], Prediction)
