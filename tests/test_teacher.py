"""The scripted teacher answers as B-Pref's teacher models say."""

import math

import numpy as np
import pytest

from trainer.teacher import ScriptedTeacher, TeacherConfig


def test_rational_teacher_prefers_more_progress():
    teacher = ScriptedTeacher(TeacherConfig())
    assert teacher.label(np.array([0.1, 0.1]), np.array([0.0, 0.05])) == "left"
    assert teacher.label(np.array([-0.1, 0.0]), np.array([0.0, 0.05])) == "right"
    assert teacher.label(np.array([0.1, 0.0]), np.array([0.0, 0.1 + 1e-4])) == "equal"


def test_myopic_teacher_weights_the_end():
    # far-sighted: left made more progress in total; myopic: right did better at the end
    left, right = np.array([0.5, 0.0]), np.array([0.0, 0.3])
    assert ScriptedTeacher(TeacherConfig(gamma=1.0)).label(left, right) == "left"
    assert ScriptedTeacher(TeacherConfig(gamma=0.5)).label(left, right) == "right"


def test_skip_threshold_and_mistakes():
    skipper = ScriptedTeacher(TeacherConfig(skip_threshold=0.05))
    assert skipper.label(np.array([0.01]), np.array([0.02])) == "skip"
    assert skipper.label(np.array([0.01]), np.array([0.2])) == "right"
    liar = ScriptedTeacher(TeacherConfig(epsilon=1.0))
    assert liar.label(np.array([0.3]), np.array([0.0])) == "right"


def test_stochastic_teacher_follows_bradley_terry():
    teacher = ScriptedTeacher(TeacherConfig(beta=10.0, equal_threshold=0.0), seed=3)
    answers = [teacher.label(np.array([0.1]), np.array([0.0])) for _ in range(4000)]
    expected = 1 / (1 + math.exp(-10.0 * 0.1))
    assert answers.count("left") / len(answers) == pytest.approx(expected, abs=0.03)


def test_bad_teacher_options_are_rejected():
    for bad in (TeacherConfig(beta=0), TeacherConfig(gamma=1.5), TeacherConfig(epsilon=-0.1)):
        with pytest.raises(ValueError):
            bad.validate()
