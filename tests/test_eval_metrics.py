"""Evaluation metrics against hand-computed cases; the existence parser against the generator."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from model.data.answers import parse_yes_no
from model.data.drivelm import DriveLMFile, KeyFrame, QAItem, SceneQA, iter_qa
from model.data.ego3d import Ego3DItem, format_options
from model.data.existence_query import VIEWS, ExistenceQuery, parse_existence_question
from model.data.geometry import EGO_CENTER_X, EGO_SIZE_LWH, make_transform, rot_z
from model.data.rig import make_rig
from model.data.sample import DETECTION_CLASSES, Box3D, CameraView, DataError, Sample
from model.data.world.questions import QUESTION_STATUSES, existence_question, make_drivelm_scene
from model.drive.planning import (
    ClosedLoopRun,
    OrientedBoxes,
    collision_rates,
    impact_speed,
    l2_at_mean_per_plan,
    l2_report,
    neuroncap_score,
    plan_collisions,
    summarize_over_seeds,
    summarize_runs,
)
from model.eval import language
from model.eval.ego3d_eval import ego3d_scores, parse_choice, parse_distance, unparsed_distance_error
from model.eval.existence import collect_existence_questions
from model.eval.language import (
    DriveLMPrediction,
    JavaMissingError,
    challenge_test_file,
    drivelm_evaluate,
    drivelm_match,
    drivelm_predictions,
    language_scores,
    load_drivelm_predictions,
    save_drivelm_predictions,
)
from model.eval.metrics import binary_scores, existence_report
from model.eval.rows import unparsed_majority
from model.eval.tables import (
    PAPER_TABLE1,
    Row,
    check_claims,
    downsampling_table,
    existence_values,
    paired_difference_ci,
    planning_values,
    subset_cells,
    table1,
    table2,
    table3,
    table4,
    vqa_ablation_table,
)

# ---------------------------------------------------------------------------------------------
# A small synthetic scene (the generator's inputs), built from the project's camera rig

RIG = make_rig(0.25)
SIZES = {
    "vehicle.car": (4.5, 1.9, 1.6),
    "vehicle.truck": (8.0, 2.5, 3.2),
    "vehicle.bus.rigid": (11.0, 2.9, 3.4),
    "vehicle.trailer": (9.0, 2.5, 3.5),
    "vehicle.construction": (6.0, 2.8, 3.0),
    "vehicle.bicycle": (1.8, 0.6, 1.3),
    "vehicle.motorcycle": (2.1, 0.8, 1.4),
    "human.pedestrian.adult": (0.6, 0.7, 1.75),
    "movable_object.barrier": (0.5, 2.0, 1.0),
    "movable_object.trafficcone": (0.4, 0.4, 0.7),
}
# (token, category, attribute, ego xy, velocity xy): static in the ego frame over the few frames used.
OBJECTS = [
    ("lead", "vehicle.car", "vehicle.moving", (20.0, 0.0), (3.0, 0.0)),  # front
    ("parked", "vehicle.car", "vehicle.parked", (5.0, 12.0), (0.0, 0.0)),  # front left
    ("truck", "vehicle.truck", "vehicle.stopped", (-15.0, -4.0), (0.0, 0.0)),  # back
    ("bus", "vehicle.bus.rigid", "vehicle.moving", (10.0, -20.0), (-4.0, 0.0)),  # front right
    ("trailer", "vehicle.trailer", "vehicle.parked", (-8.0, 14.0), (0.0, 0.0)),  # back left
    ("crane", "vehicle.construction", "vehicle.parked", (-6.0, -14.0), (0.0, 0.0)),  # back right
    ("bike", "vehicle.bicycle", "cycle.without_rider", (8.0, 9.0), (0.0, 0.0)),  # front left
    ("moto", "vehicle.motorcycle", "cycle.with_rider", (-6.0, -3.0), (5.0, 0.0)),  # back
    ("walker", "human.pedestrian.adult", "pedestrian.moving", (14.0, -6.0), (0.0, 1.2)),  # front
    ("stander", "human.pedestrian.adult", "pedestrian.standing", (-9.0, 7.0), (0.0, 0.0)),  # back
    ("barrier", "movable_object.barrier", "", (25.0, 7.0), (0.0, 0.0)),  # front
    ("cone", "movable_object.trafficcone", "", (6.0, -9.0), (0.0, 0.0)),  # front right
    ("far", "vehicle.truck", "vehicle.parked", (70.0, 0.0), (0.0, 0.0)),  # front, beyond ±51.2 m
    ("unknown", "vehicle.car", "", (-30.0, -20.0), (0.0, 0.0)),  # back; no attribute, still: unknown
]


def make_samples(objects=OBJECTS, frames: int = 3, scene: str = "scene-e") -> list[Sample]:
    samples = []
    for i in range(frames):
        boxes = tuple(
            Box3D(
                token=f"{token}-{i}",
                center_ego=np.array([x, y, SIZES[category][2] / 2]),
                size_lwh=np.array(SIZES[category]),
                yaw_ego=0.0,
                category=category,
                attributes=(attribute,) if attribute else (),
                velocity_ego=np.array(velocity, dtype=float),
                instance_token=token,
            )
            for token, category, attribute, (x, y), velocity in objects
        )
        cameras = {
            name: CameraView(
                name, Path(f"/d/samples/{name}/{scene}-{i}.jpg"), c.K, c.T_ego_from_cam, c.width, c.height
            )
            for name, c in RIG.items()
        }
        samples.append(
            Sample(
                token=f"{scene}-{i}",
                timestamp=1_000_000 + 500_000 * i,
                scene_token=scene,
                scene_name=scene,
                cameras=cameras,
                T_global_from_ego=make_transform(rot_z(0.0), (4.0 * i, 0.0, 0.0)),
                boxes=boxes,
            )
        )
    return samples


@pytest.fixture(scope="module")
def samples() -> list[Sample]:
    return make_samples()


@pytest.fixture(scope="module")
def scene_file(samples) -> DriveLMFile:
    return DriveLMFile({"scene-e": make_drivelm_scene(samples, "A street.", {}, seed=3)})


def _file(frames: dict[str, list[QAItem]], category: str = "perception") -> DriveLMFile:
    key_frames = {token: KeyFrame({}, {category: tuple(items)}, {}) for token, items in frames.items()}
    return DriveLMFile({"scene-e": SceneQA(None, key_frames)})


# ---------------------------------------------------------------------------------------------
# Existence: parsing, filter, scores


def test_parser_inverts_every_phrasing_the_generator_can_produce():
    for cls, statuses in QUESTION_STATUSES.items():
        for status in statuses:
            for view in VIEWS:
                question = existence_question(cls, status, view)
                assert parse_existence_question(question) == ExistenceQuery(cls, status, view), question


def test_parser_on_generated_frames_round_trips_and_the_filter_keeps_them(samples, scene_file):
    questions = [
        r.item.question for r in iter_qa(scene_file, ("perception",)) if r.item.question.startswith("Are")
    ]
    assert len(questions) >= 6
    for question in questions:
        query = parse_existence_question(question)
        assert query is not None, question
        assert existence_question(query.cls, query.status, query.view) == question
    # The generator's answers come from the same range-filtered annotations: nothing is dropped.
    existence = collect_existence_questions(scene_file, {s.token: s for s in samples})
    assert existence.filtered and existence.parsed == len(questions) == existence.kept
    assert existence.dropped_contradicted == existence.dropped_undetermined == 0
    assert {q.answer for q in existence.questions} == {True, False}


@pytest.mark.parametrize(
    ("question", "expected"),
    [
        ("Is there a moving car in the front left?", ExistenceQuery("car", "moving", "front left")),
        (
            "Is there a standing pedestrian to the back-right of the ego car?",
            ExistenceQuery("pedestrian", "standing", "back right"),
        ),
        ("Are there any cones in front of the ego car?", ExistenceQuery("traffic_cone", "", "front")),
        (
            "Is there a bicycle without a rider behind the ego vehicle?",
            ExistenceQuery("bicycle", "without_rider", "back"),
        ),
        (
            "Are there sitting pedestrians to the front of the ego car?",
            ExistenceQuery("pedestrian", "sitting", "front"),
        ),
        ("Is there any traffic element in the front view?", None),
        ("What are objects to the front of the ego car?", None),
        ("Are there parked pedestrians to the front of the ego car?", None),  # no such status
        ("Are there moving bicycles with riders to the back of the ego car?", None),  # two statuses
    ],
)
def test_parser_accepts_drivelm_variants_and_rejects_other_questions(question, expected):
    assert parse_existence_question(question) == expected


def test_filter_drops_far_contradicted_and_undetermined_questions(samples):
    token = samples[0].token
    items = [
        QAItem("Are there moving cars to the front of the ego car?", "Yes."),  # lead car, 20 m: kept
        QAItem("Are there parked trucks to the front of the ego car?", "Yes."),  # only the 70 m one: dropped
        QAItem("Are there barriers to the front of the ego car?", "No."),  # a barrier is there: dropped
        QAItem("Are there parked cars to the back of the ego car?", "No."),  # a car of unknown status
        QAItem("What are objects to the front of the ego car?", "There is one car."),  # not existence
    ]
    data = _file({token: items})
    existence = collect_existence_questions(data, {token: samples[0]})
    assert [q.question for q in existence.questions] == [items[0].question]
    assert (existence.parsed, existence.dropped_contradicted, existence.dropped_undetermined) == (4, 2, 1)
    unfiltered = collect_existence_questions(data, None)
    assert not unfiltered.filtered and unfiltered.kept == 4
    with pytest.raises(DataError, match="no sample for key frame"):
        collect_existence_questions(data, {})
    bad = _file({token: [QAItem("Are there cars to the front of the ego car?", "Two.")]}, "perception")
    with pytest.raises(DataError, match="expected yes or no"):
        collect_existence_questions(bad, None)


def test_yes_no_parsing():
    assert parse_yes_no("Yes.") is True
    assert parse_yes_no("  no, but there is a truck") is False
    assert parse_yes_no("Maybe yes") is None
    assert parse_yes_no("") is None
    assert parse_yes_no(None) is None


def test_binary_scores_hand_case():
    #            tp    fn     fp     tn    invalid on yes, invalid on no
    predicted = [True, False, True, False, None, None, True]
    truth = [True, True, False, False, True, False, True]
    s = binary_scores(predicted, truth)
    assert (s.tp, s.fn, s.fp, s.tn, s.invalid_yes, s.invalid_no, s.n) == (2, 1, 1, 1, 1, 1, 7)
    assert s.accuracy == pytest.approx(3 / 7)
    assert s.precision == pytest.approx(2 / 3)
    assert s.recall == pytest.approx(2 / 4)  # the unparsed answer on a "Yes." is a missed positive
    assert s.f1 == pytest.approx(2 * (2 / 3) * 0.5 / (2 / 3 + 0.5))
    empty = binary_scores([False], [False])
    assert (empty.precision, empty.recall, empty.f1) == (0.0, 0.0, 0.0)


def test_existence_report_gives_micro_avg_and_class_mean():
    classes = ["car"] * 8 + ["bus"] * 2
    truth = [True] * 10
    predicted = [True] * 8 + [True, False]  # cars 8/8, buses 1/2
    report = existence_report(classes, predicted, truth)
    assert list(report.per_class) == ["car", "bus"]  # DETECTION_CLASSES order, present classes only
    assert report.average == pytest.approx(0.9)  # the paper's Avg.: question-weighted
    assert report.macro_accuracy == pytest.approx(0.75)
    with pytest.raises(ValueError, match="unknown detection classes"):
        existence_report(["lorry"], [True], [True])


def test_paper_avg_column_is_question_weighted():
    """The documented reading of the paper's Avg.: its class mean differs from its printed Avg."""
    row = PAPER_TABLE1["InternVL3-1B, B_UniAD"]
    class_mean = np.mean([row[c] for c in DETECTION_CLASSES])
    assert class_mean == pytest.approx(89.92, abs=0.01) and row["avg"] == 90.8


# ---------------------------------------------------------------------------------------------
# DriveLM: the official match rule and evaluation loop


def test_drivelm_match_uses_a_strict_16_pixel_l1_threshold():
    gt = "<c1,CAM_FRONT,100.0,200.0>"
    assert drivelm_match("<c1,CAM_FRONT,115.9,200.0>", gt)[1] == pytest.approx(1.0, abs=1e-6)
    assert drivelm_match("<c1,CAM_FRONT,108.0,207.9>", gt)[1] == pytest.approx(1.0, abs=1e-6)  # L1 15.9
    assert drivelm_match("<c1,CAM_FRONT,116.1,200.0>", gt)[1] == pytest.approx(0.0, abs=1e-6)
    assert drivelm_match("<c1,CAM_FRONT,108.1,208.0>", gt)[1] == pytest.approx(0.0, abs=1e-6)  # L1 16.1


def test_drivelm_match_is_greedy_in_prediction_order():
    # (6, 0) takes the GT (10, 0) first, then (0, 0) takes (0, 0): both hit.
    matched, f1 = drivelm_match("6.0 0.0 and 0.0 0.0", "0.0 0.0 10.0 0.0")
    assert matched == [(10.0, 0.0), (0.0, 0.0)] and f1 == pytest.approx(1.0, abs=1e-6)
    # (5, 0) uses up the only GT pair; the exact (0, 0) after it is a false positive.
    assert drivelm_match("5.0 0.0 0.0 0.0", "0.0 0.0")[1] == pytest.approx(2 / 3, abs=1e-6)
    assert drivelm_match("1.5 2.5 9.9", "1.5 2.5")[1] == pytest.approx(1.0, abs=1e-6)  # odd: last dropped
    assert drivelm_match("no numbers", "none either")[1] == 0.0  # the official 1e-8 terms
    with pytest.raises(DataError, match="coordinates come in pairs"):
        drivelm_match("1.0 2.0", "1.0 2.0 3.0")


def test_drivelm_evaluate_follows_the_official_loop():
    def qa(question: str, answer: str, tag: int) -> QAItem:
        return QAItem(question, answer, extras={"tag": [tag]})

    frame = KeyFrame(
        {},
        {
            "perception": (
                qa(
                    "What are the important objects?",
                    "<c1,CAM_FRONT,100.0,200.0> and <c2,CAM_BACK,300.0,400.0>.",
                    3,
                ),
                qa("What is the moving status of object <c1,CAM_FRONT,100.0,200.0>?", "Going ahead.", 0),
            ),
            "prediction": (qa("Would <c2,CAM_BACK,300.0,400.0> be in the moving direction?", "No.", 0),),
            "behavior": (
                qa("Predict the behavior of the ego vehicle.", "The ego vehicle is going straight.", 0),
            ),
        },
        {},
    )
    data = DriveLMFile({"s": SceneQA(None, {"f": frame})})
    answers = {
        "s_f_0": "<c1,CAM_FRONT,110.0,205.0> and <c2,CAM_BACK,310.0,406.1>.",  # L1 15 hit, 16.1 miss
        "s_f_1": "Going ahead.",
        "s_f_2": "No.",  # c2 is not in the frame's graph: skipped
        "s_f_3": "The ego vehicle is turning left.",
    }
    scores = drivelm_evaluate(data, answers)
    assert scores.accuracy == pytest.approx(0.5)
    assert scores.match == pytest.approx(50.0, abs=1e-4)
    assert scores.counts == {"accuracy": 2, "language": 0, "match": 1, "skipped_by_graph": 1}
    assert scores.language is None and scores.gpt is None
    with pytest.raises(KeyError, match="no prediction"):
        drivelm_evaluate(data, {"s_f_0": ""})
    untagged = DriveLMFile({"s": SceneQA(None, {"f": KeyFrame({}, {"behavior": (QAItem("Q?", "A."),)}, {})})})
    with pytest.raises(DataError, match="no 'tag'"):
        drivelm_evaluate(untagged, {"s_f_0": "A."})


def test_challenge_test_file_and_perfect_answers(scene_file):
    test = challenge_test_file(scene_file)
    frame = next(iter(test.scenes["scene-e"].key_frames.values()))
    assert [i.extras["tag"] for i in frame.items("behavior")] == [[0]]
    assert [i.extras["tag"] for i in frame.items("planning")] == [[1], [1], [1]]
    assert [i.extras["tag"] for i in frame.items("prediction")][0] == [3]
    assert frame.key_object_infos == {} and "key_object_infos" in frame.absent
    answers = {r.eval_id: r.item.answer for r in iter_qa(test)}
    scores = drivelm_evaluate(test, answers)  # PTB tokenizer (Java) for the tag-2 language items
    assert scores.accuracy == 1.0 and scores.match == pytest.approx(100.0, abs=1e-4)
    assert scores.counts["skipped_by_graph"] == 0 and scores.language.bleu4 == pytest.approx(1.0, abs=1e-6)


def test_predictions_file_round_trips(tmp_path, scene_file):
    records = list(iter_qa(scene_file))[:3]
    predictions = drivelm_predictions(records, {r.eval_id: "Yes." for r in records})
    assert predictions[0] == DriveLMPrediction(
        records[0].eval_id, records[0].item.question, records[0].item.answer, "Yes."
    )
    path = tmp_path / "output.json"
    save_drivelm_predictions(predictions, path)
    assert load_drivelm_predictions(path) == predictions
    path.write_text('[{"id": "x", "question": "q", "answer": "a"}]')
    with pytest.raises(DataError, match="missing keys"):
        load_drivelm_predictions(path)
    with pytest.raises(KeyError, match="no answer"):
        drivelm_predictions(records, {})


# ---------------------------------------------------------------------------------------------
# Language metrics


def test_language_scores_with_meteor_in_one_call():
    references = ["The ego vehicle is going straight.", "There are two cars to the back of the ego car."]
    scores = language_scores(references, references, meteor=True)
    assert scores.bleu4 == pytest.approx(1.0, abs=1e-6) and scores.rouge_l == pytest.approx(1.0)
    assert 0.9 < scores.meteor <= 1.0
    assert scores.as_dict()["Bleu_4"] == scores.bleu4 and scores.count == 2


def test_language_scores_rank_answers_and_survive_empty_and_multiline():
    references = [
        "The ego vehicle is going straight. The ego vehicle is driving slowly.",
        "There is one truck and one barrier to the front left of the ego car.",
        "The ego vehicle should keep going ahead at the same speed.",
    ]
    good = language_scores(references, references, meteor=False)
    bad = language_scores(["A dog.", "", "The\nego\nvehicle stops."], references, meteor=False)
    assert good.meteor is None
    assert good.bleu4 > bad.bleu4 and good.rouge_l > bad.rouge_l and good.cider > bad.cider
    with pytest.raises(ValueError, match="predictions for"):
        language_scores(["a"], ["a", "b"])


def test_language_scores_say_when_java_is_missing(monkeypatch):
    monkeypatch.setattr(language.shutil, "which", lambda name: None)
    with pytest.raises(JavaMissingError, match="java -version"):
        language_scores(["a"], ["a"], meteor=False)


# ---------------------------------------------------------------------------------------------
# Ego3D


def test_ego3d_scores_hand_case():
    images = {"Front": "f.jpg"}
    loc = format_options(("Front", "Back", "Right", "Left"))
    items = [
        Ego3DItem("Localization", images, "Where?", "B", loc, "nuscenes"),
        Ego3DItem("Localization", images, "Where?", "B", loc, "nuscenes"),
        Ego3DItem("Localization", images, "Where?", "C", loc, "nuscenes"),
        Ego3DItem(
            "Object_Centric_Relative_Distance",
            images,
            "Closer?",
            "A",
            format_options(("Ego car", "Truck")),
            "nuscenes",
        ),
        Ego3DItem("Object_Centric_Absolute_Distance", images, "How far?", "13.70", None, "nuscenes"),
        Ego3DItem("Object_Centric_Absolute_Distance", images, "How far?", "5.00", None, "nuscenes"),
        Ego3DItem("Object_Centric_Absolute_Distance", images, "How far?", "9.00", None, "nuscenes"),
    ]
    answers = ["B. Back", "Back", "I cannot tell", "(A)", "About 12.2 meters.", "8", "far"]
    scores = ego3d_scores(items, answers)
    assert scores.accuracy == {"Localization": pytest.approx(2 / 3), "Object_Centric_Relative_Distance": 1.0}
    assert scores.mcq_average == pytest.approx(3 / 4) and scores.mcq_macro == pytest.approx((2 / 3 + 1) / 2)
    assert scores.mcq_invalid == 1 and scores.distance_invalid == 1
    assert scores.mcq_correct == (True, True, False, True)  # MCQ items in order; its mean is mcq_average
    # "far" names no number: it counts as the worst answer in range, 144.8 - 9 m off.
    worst = unparsed_distance_error(9.0)
    assert worst == pytest.approx(2 * 51.2 * math.sqrt(2) - 9.0)
    assert scores.distance_errors == pytest.approx((1.5, 3.0, worst))
    assert scores.distance_l1 == pytest.approx((1.5 + 3.0 + worst) / 3)
    assert parse_choice("d", loc) is None  # letters are capitals, as the benchmark writes them
    assert parse_choice("left.", loc) == "D" and parse_distance("-3.5 m") == -3.5


# ---------------------------------------------------------------------------------------------
# Planning


def test_l2_conventions_hand_case():
    target = np.zeros((1, 6, 2))
    target[0, :, 0] = [1, 2, 3, 4, 5, 6]  # errors 1..6 m against a plan that stays put
    report = l2_report(np.zeros((1, 6, 2)), target)
    assert report.at == {1: 2.0, 2: 4.0, 3: 6.0}  # UniAD: waypoints 1, 3, 5
    assert report.average == {1: 1.5, 2: 2.5, 3: 3.5}  # VAD / ST-P3: mean up to t
    assert report.at_mean == pytest.approx(4.0) and report.count == 1
    plans = np.concatenate([target, 3 * target])  # against two plans that stay put
    per_plan = l2_at_mean_per_plan(np.zeros((2, 6, 2)), plans)
    assert per_plan.tolist() == [4.0, 12.0]  # each plan's mean of its L2 at 1, 2, 3 s
    assert per_plan.mean() == pytest.approx(l2_report(np.zeros((2, 6, 2)), plans).at_mean)
    valid = np.ones((2, 6), dtype=bool)
    valid[1, 4:] = False  # the second plan's target ends after 2 s
    two = l2_report(np.zeros((2, 6, 2)), np.concatenate([target, 2 * target]), valid)
    assert two.at[1] == pytest.approx(3.0) and two.at[3] == pytest.approx(6.0) and two.count == 1


def _box(x: float, y: float, yaw: float, length: float = 2.0, width: float = 2.0) -> OrientedBoxes:
    return OrientedBoxes(np.array([[x, y]]), np.array([yaw]), np.array([[length, width]]))


def test_collision_on_rotated_rectangles_and_a_near_miss():
    # One waypoint 5 m ahead: the ego footprint is centred at x = 5 + EGO_CENTER_X, half sizes (2.04, 0.925).
    plan = np.array([[5.0, 0.0]])
    cx, half_w = 5.0 + EGO_CENTER_X, EGO_SIZE_LWH[1] / 2
    corner_x = cx + EGO_SIZE_LWH[0] / 2
    r = math.sqrt(2)  # a 2 x 2 m square turned 45° reaches sqrt(2) from its centre
    assert plan_collisions(plan, [_box(cx, half_w + r - 0.1, math.pi / 4)])[0]  # a corner pokes in
    assert not plan_collisions(plan, [_box(cx, half_w + r + 0.05, math.pi / 4)])[0]
    # Diagonally off the ego's front-left corner: the boxes' axis-aligned hulls overlap, the boxes don't.
    assert not plan_collisions(plan, [_box(corner_x + 0.8, half_w + 0.8, math.pi / 4)])[0]  # 0.13 m gap
    assert plan_collisions(plan, [_box(corner_x + 0.6, half_w + 0.6, math.pi / 4)])[0]
    assert not plan_collisions(plan, [OrientedBoxes.empty()])[0]


def test_collision_follows_the_heading_of_the_path():
    # Driving left along +y: the footprint turns with the path, so a box beside the straight-ahead
    # footprint but on the turned one is hit.
    plan = np.array([[0.0, 1.0], [0.0, 3.0]])
    box = _box(0.0, 3.0 + EGO_CENTER_X, 0.0, length=1.0, width=1.0)
    assert plan_collisions(plan, [OrientedBoxes.empty(), box]).tolist() == [False, True]
    rates_at, rates_avg = collision_rates(np.array([[False, True, False, False, False, True], [False] * 6]))
    assert rates_at == {1: 0.5, 2: 0.0, 3: 0.5} and rates_avg[1] == pytest.approx(0.25)


def test_neuroncap_score_hand_cases():
    assert neuroncap_score(None, 10.0) == 5.0
    assert neuroncap_score(5.0, 10.0) == pytest.approx(2.0)
    assert neuroncap_score(0.0, 10.0) == pytest.approx(4.0)  # a touch still costs a star
    assert neuroncap_score(12.0, 10.0) == 0.0
    assert impact_speed(np.array([3.0, 4.0]), np.array([0.0, 0.0])) == pytest.approx(5.0)
    with pytest.raises(ValueError, match="reference impact speed"):
        neuroncap_score(1.0, 0.0)


def test_neuroncap_aggregates_per_scenario_then_type_then_seeds():
    def run(kind: str, scenario: str, seed: int, v: float | None) -> ClosedLoopRun:
        return ClosedLoopRun(kind, scenario, seed, v, reference_speed=10.0)

    seed0 = [
        run("stationary", "st-a", 0, None),  # 5
        run("stationary", "st-a", 0, 10.0),  # 0   -> scenario 2.5
        run("stationary", "st-b", 0, None),  # 5   -> type 3.75
        run("frontal", "fr-a", 0, 5.0),  # 2       -> type 2
        run("side", "si-a", 0, None),  # 5         -> type 5
    ]
    summary = summarize_runs(seed0)
    assert summary.per_type["stationary"] == (pytest.approx(3.75), pytest.approx(0.25))
    assert summary.score == pytest.approx((3.75 + 2 + 5) / 3)  # not the run mean, 3.4
    assert summary.collision_rate == pytest.approx((0.25 + 1 + 0) / 3)
    seed1 = [run(r.scenario_type, r.scenario, 1, None) for r in seed0]  # all avoided: 5
    over = summarize_over_seeds(seed0 + seed1)
    assert over.score.mean == pytest.approx(((3.75 + 2 + 5) / 3 + 5) / 2)
    assert over.score.std == pytest.approx(np.std([(3.75 + 2 + 5) / 3, 5.0], ddof=1)) and over.score.n == 2
    assert over.mean_impact_speed == pytest.approx(7.5)
    with pytest.raises(ValueError, match="scenario type"):
        ClosedLoopRun("rear", "x", 0, None, 1.0)


# ---------------------------------------------------------------------------------------------
# Tables


def test_table1_prints_paper_rows_and_flags_a_disagreement():
    lm = existence_report(["car", "car", "bus"], [True, False, False], [True, True, True])
    majority = existence_report(["car", "car", "bus"], [True, True, True], [True, True, True])
    rows = [
        Row("Majority class", existence_values(majority), paper="Majority class"),
        Row("BEVLM (B tokens)", existence_values(lm), paper="InternVL3-1B, B_UniAD"),
    ]
    text = table1(rows)
    assert "| *paper: Majority class* | 92.7 |" in text
    bevlm_line = next(line for line in text.splitlines() if line.startswith("| BEVLM (B tokens)"))
    assert "disagrees: BEV tokens beat the majority class (Avg.)" in bevlm_line
    assert "| 33.3 |" in bevlm_line  # Avg. = 1/3 correct
    claims = {c.claim.text: c for c in check_claims("table1", rows)}
    checked = claims["BEV tokens beat the majority class (Avg.)"]
    assert checked.paper_holds and checked.ours == (pytest.approx(100 / 3), 100.0) and checked.agrees is False
    assert claims["BEV tokens beat the linear probe (Avg.)"].ours is None  # no probe row: not checked
    assert "**disagrees**" in text and "not run here" in text


def test_a_model_that_rarely_answers_yes_or_no_cannot_win_a_claim_by_default():
    classes, truth = ["car"] * 4, [True, False, True, False]
    bevlm = existence_report(classes, [True, False, False, True], truth)  # 2 of 4 right
    silent = existence_report(classes, [None, None, None, True], truth)  # 3 of 4 unparsed, 0 right
    assert unparsed_majority(bevlm) is None and unparsed_majority(None) is None
    assert unparsed_majority(silent) == "3 of 4 answers were neither Yes nor No"
    rows = [
        Row("BEVLM (B tokens)", existence_values(bevlm), paper="InternVL3-1B, B_UniAD"),
        Row(
            "BEVLM (I tokens)",
            existence_values(silent),
            "InternVL3-1B, I_UniAD",
            {},
            unparsed_majority(silent),
        ),
    ]
    (claim,) = check_claims("table2", rows)
    assert claim.ours == (50.0, 0.0) and claim.ours_holds  # the numbers alone would say "reproduced"
    assert claim.agrees is None and claim.unchecked == "3 of 4 answers were neither Yes nor No"
    text = table2(rows)
    assert "not checked: BEV tokens beat image tokens" in text and "3 of 4 answers were neither" in text
    assert "| not judged: 3 of 4 answers were neither Yes nor No |" in text
    # Half unparsed is still judged: the rule only removes rows that mostly did not answer.
    half = existence_report(classes, [None, None, True, False], truth)
    assert unparsed_majority(half) is None


def test_paired_bootstrap_interval_hand_cases():
    a = [1.0, 0.0, 1.0, 1.0, 0.0, 1.0]
    assert paired_difference_ci(a, a) == (0.0, 0.0)  # the same answers: no difference at all
    assert paired_difference_ci([x + 2 for x in a], a) == (2.0, 2.0)  # a constant shift is certain
    lo, hi = paired_difference_ci([1.0, 0.0] * 10, [0.0, 1.0] * 10)  # as often better as worse
    assert lo < 0 < hi and lo == pytest.approx(-hi, abs=0.11)
    assert paired_difference_ci([1.0, 0.0] * 10, [0.0, 1.0] * 10) == (lo, hi)  # seeded
    with pytest.raises(ValueError, match="equally long"):
        paired_difference_ci([1.0, 2.0], [1.0])


def test_paired_bootstrap_resamples_whole_units():
    # Ten key frames of twelve questions each; a frame's questions all go the same way. Counted as 120
    # independent draws the interval is narrow; counted as the 10 frames they are, it is wide.
    frames = [f"frame{f}" for f in range(10) for _ in range(12)]
    a = [1.0 if int(f[5:]) % 2 else 0.0 for f in frames]
    b = [0.0] * len(a)
    per_question = paired_difference_ci(a, b)
    per_frame = paired_difference_ci(a, b, units=frames)
    assert per_question[1] - per_question[0] < 0.6 * (per_frame[1] - per_frame[0])
    assert per_frame[0] < 0.5 < per_frame[1]
    # One item per unit is the plain paired bootstrap.
    assert paired_difference_ci(a, b, units=list(range(len(a)))) == per_question
    with pytest.raises(ValueError, match="units"):
        paired_difference_ci(a, b, units=frames[:-1])


def _accuracy_items(correct: list[bool]) -> dict:
    return {"avg": {(f"frame{i}", i): 100.0 * c for i, c in enumerate(correct)}}


def test_claims_carry_a_paired_interval_and_say_when_the_verdict_is_within_noise():
    def rows(lm: list[bool], majority: list[bool]) -> list[Row]:
        values = [{"avg": 100 * sum(v) / len(v)} for v in (lm, majority)]
        return [
            Row("BEVLM", values[0], "InternVL3-1B, B_UniAD", per_item=_accuracy_items(lm)),
            Row("Majority", values[1], "Majority class", per_item=_accuracy_items(majority)),
        ]

    def claim(checked: list) -> object:
        return next(c for c in checked if c.claim.text == "BEV tokens beat the majority class (Avg.)")

    # 60 questions: right on 45 against the majority's 30, never worse on the same question.
    clear = claim(check_claims("table1", rows([True] * 45 + [False] * 15, [True] * 30 + [False] * 30)))
    assert clear.agrees and clear.difference_ci is not None and clear.difference_ci[0] > 0
    assert clear.settled is True and "within noise" not in clear.describe()
    # One question of 8 apart: the ordering holds but the interval covers 0.
    close = claim(check_claims("table1", rows([True] * 5 + [False] * 3, [True] * 4 + [False] * 4)))
    assert close.agrees and close.settled is False
    assert "difference [" in close.describe() and "within noise" in close.describe()
    assert "agrees (within noise)" in table1(rows([True] * 5 + [False] * 3, [True] * 4 + [False] * 4))
    # The same answers: the difference is exactly 0 on every resample, so "beats" surely fails.
    tie = claim(check_claims("table1", rows([True, False] * 4, [True, False] * 4)))
    assert tie.difference_ci == (0.0, 0.0) and tie.agrees is False and tie.settled is True
    # Rows scored on different items (one lost a question) are not paired: no interval.
    lm, majority = rows([True, False, True], [True, True, False])
    short = Row("Majority", majority.values, "Majority class", per_item={"avg": {0: 100.0, 1: 100.0}})
    unpaired = claim(check_claims("table1", [lm, short]))
    assert unpaired.difference_ci is None and unpaired.settled is None and unpaired.agrees is not None


def test_a_closeness_claim_is_settled_only_when_the_interval_is_inside_or_outside_the_tolerance():
    def detection_claim(lm: list[float], det: list[float]):
        rows = [
            Row(
                "BEVLM",
                {"avg": float(np.mean(lm))},
                "InternVL3-1B, B_UniAD",
                per_item={"avg": dict(enumerate(lm))},
            ),
            Row(
                "Detection",
                {"avg": float(np.mean(det))},
                "Detection (UniAD)",
                per_item={"avg": dict(enumerate(det))},
            ),
        ]
        return next(c for c in check_claims("table1", rows) if c.claim.tolerance is not None)

    assert detection_claim([50.0] * 20, [51.0] * 20).settled is True  # exactly 1 point apart: inside ±3
    assert detection_claim([50.0] * 20, [60.0] * 20).settled is True  # exactly 10 apart: outside
    wide = detection_claim([100.0, 0.0] * 5, [0.0, 100.0] * 5)  # 0 apart on average, but ± 50 per item
    assert wide.agrees is not None and wide.settled is False


def test_a_closeness_claim_between_two_rows_at_chance_is_not_informative():
    rows = [
        Row("BEVLM", {"avg": 55.6}, "InternVL3-1B, B_UniAD"),
        Row("Detection", {"avg": 53.8}, "Detection (UniAD)"),
    ]
    close = next(
        c for c in check_claims("table1", rows, chance={"avg": 60.0}) if c.claim.tolerance is not None
    )
    assert close.agrees is None and "not informative" in (close.unchecked or "")
    # One row above the majority class: the claim is judged again.
    rows[0] = Row("BEVLM", {"avg": 62.0}, "InternVL3-1B, B_UniAD")
    judged = next(
        c for c in check_claims("table1", rows, chance={"avg": 60.0}) if c.claim.tolerance is not None
    )
    assert judged.agrees is not None and judged.unchecked is None
    # The ordering claims are not touched by it.
    ordering = check_claims("table1", rows, chance={"avg": 60.0})
    assert all(c.unchecked is None for c in ordering)


def test_other_tables_render_in_the_paper_layouts():
    report = existence_report(["car"], [True], [True])
    assert "| *paper: InternVL3-8B, B_UniAD* | 95.3 | 95.2 | 97.7 | 96.4 |" in table2(
        [Row("BEVLM", existence_values(report), paper="InternVL3-1B, B_UniAD")]
    )
    ego = table3(
        [Row("B tokens", {"tokens": 625, "loc": 50.0, "avg": 40.0, "l1": 6.0}, text={"encoder": "3M"})]
    )
    assert "| B tokens | 3M | 625 | 50.00 |" in ego and "| *paper: B_UniAD* | 44M | 2500 | 67.44 |" in ego
    l2 = l2_report(np.zeros((1, 6, 2)), np.ones((1, 6, 2)))
    runs = [ClosedLoopRun("frontal", "a", s, v, 10.0) for s, v in ((0, None), (1, 5.0))]
    planning = planning_values(l2, summarize_over_seeds(runs))
    e2e = table4([Row("Distilled", planning, paper="UniAD, Distilled BEV 1B")])
    assert "3.50 ± 2.12" in e2e and "| *paper: UniAD, Baseline BEV* | 0.50 | 0.99 | 1.67 | 1.05 |" in e2e
    assert "2.38 ± 1.52" in e2e
    ablation = vqa_ablation_table([Row("all", planning, text=subset_cells(frozenset({"planning"})))])
    assert "| all |  |  |  | ✓ |" in ablation and "| 6.11 |" in ablation
    assert "| *paper: InternVL3-1B, Max. Pool* | 0.468 | 0.682 | 0.606 | 3.765 |" in downsampling_table([])
    with pytest.raises(ValueError, match="unknown VQA subsets"):
        subset_cells(frozenset({"driving"}))
