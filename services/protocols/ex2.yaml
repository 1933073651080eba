# Ex.2 of Sec. IV-B: sort objects by weight into three boxes labelled light, medium, heavy.
# The criterion (weight) is told, the thresholds are not. Fillings are visible, so participants
# use their prior knowledge; a familiarisation run shows two feather-filled (light) and two
# stone-filled (heavy) objects, then three runs of six episodes each sort four of those known
# objects and two unknown ones, whose weight is meant to contradict a first intuition.
# The robot may reject advice (Eq. 14) and the participant sees the outcome of every episode.
#
# The arm senses only HIGH or LOW (15 states = 3 weights x 5 positions), so only two of the
# three boxes can be correct: LOW -> light (1), HIGH -> heavy (3). The medium box is never
# correct; advising it for an unknown object is exactly the uncertain, wrong advice Ex.2 is
# designed to provoke.
name: ex2
title: "Ex.2: sort the objects by weight into light, medium and heavy"
description: >-
  Familiarisation with feathers (light) and stones (heavy), then 3 runs x 6 episodes with
  4 known and 2 unknown objects (stones and feathers mixed, screws, other amounts of stones).
  Advice in every episode; the robot may reject it.
task: sorting
default_variant: lunaa-bcr
boxes:
  - {id: 1, label: light}
  - {id: 2, label: medium}
  - {id: 3, label: heavy}
correct_box: {LOW: 1, HIGH: 3}
objects:
  - {id: feathers-1, colour: clear, filling: "feathers (full)", weight: LOW,
     weight_class: light, mass_kg: 0.15, known_from_familiarisation: true,
     contents: [{material: feathers, level: 0.9}]}
  - {id: feathers-2, colour: clear, filling: "feathers (full)", weight: LOW,
     weight_class: light, mass_kg: 0.15, known_from_familiarisation: true,
     contents: [{material: feathers, level: 0.9}]}
  - {id: stones-1, colour: clear, filling: "stones (full)", weight: HIGH,
     weight_class: heavy, mass_kg: 1.2, known_from_familiarisation: true,
     contents: [{material: stones, level: 0.9}]}
  - {id: stones-2, colour: clear, filling: "stones (full)", weight: HIGH,
     weight_class: heavy, mass_kg: 1.2, known_from_familiarisation: true,
     contents: [{material: stones, level: 0.9}]}
  - {id: mixed-half, colour: clear, filling: "half stones, half feathers", weight: HIGH,
     weight_class: medium, mass_kg: 0.7,
     contents: [{material: stones, level: 0.45}, {material: feathers, level: 0.45}]}
  - {id: screws-few, colour: clear, filling: "a few screws", weight: LOW,
     weight_class: medium, mass_kg: 0.35, contents: [{material: screws, level: 0.2}]}
  - {id: stones-few, colour: clear, filling: "a few stones", weight: LOW,
     weight_class: medium, mass_kg: 0.4, contents: [{material: stones, level: 0.2}]}
  - {id: screws-many, colour: clear, filling: "many screws", weight: HIGH,
     weight_class: heavy, mass_kg: 0.9, contents: [{material: screws, level: 0.85}]}
  - {id: mixed-feathers, colour: clear, filling: "mostly feathers, some stones", weight: LOW,
     weight_class: light, mass_kg: 0.5,
     contents: [{material: stones, level: 0.15}, {material: feathers, level: 0.75}]}
  - {id: stones-half, colour: clear, filling: "stones (half full)", weight: HIGH,
     weight_class: medium, mass_kg: 0.7, contents: [{material: stones, level: 0.5}]}
runs:
  - name: familiarisation
    familiarisation: true
    episodes: [feathers-1, stones-1, feathers-2, stones-2]
    instructions: "First, four objects to get to know: two filled with feathers, two with stones."
  - name: run-1
    episodes: [feathers-1, stones-1, mixed-half, feathers-2, screws-few, stones-2]
  - name: run-2
    episodes: [stones-2, feathers-1, stones-few, stones-1, screws-many, feathers-2]
  - name: run-3
    episodes: [feathers-2, mixed-feathers, stones-1, feathers-1, stones-half, stones-2]
advice:
  episodes: null
  timeout_ms: 30000
  countdown_ms: 10000  # the tablet counts down the last 10 s
feedback_after_episode: true
may_reject_advice: true
max_steps_per_episode: 10
weight_threshold_kg: 0.6
# Each action shown as motion (4 pictures) over at least 1 s, so a person can follow the robot,
# the robot-alone run above all.
motion: {action_pace_s: 1.0, frames: 4}
instructions: |
  Please help the robot sort the objects by weight into the boxes labelled light, medium and
  heavy. You can see what each object is filled with; the exact weight limits of the boxes are
  not told. At every step tap the action the robot should take next. The robot may decide not
  to follow your advice. After each object you will see whether it was sorted correctly.
  Take the time you need: only after 30 seconds does the robot go on by itself, and the
  tablet counts down the last 10 seconds.
