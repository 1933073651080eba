# Ex.1B of Sec. IV-B: sort blue and orange objects into two boxes labelled blue and orange.
# The sorting criterion is the hidden weight, not the colour, and it is never told: the colour
# labels give participants a false prior, so their box advice is partly wrong (state-dependent
# incorrect advice) while their task-structure advice (go to object, grasp) is right.
# Feedback after every episode: participants may start to question their colour prior.
name: ex1b
title: "Ex.1B: sort the blue and orange objects (feedback after each object)"
description: >-
  Two boxes with colour labels matching the object colours; the correct box depends on the
  weight (HIGH -> box 1, LOW -> box 2), so colour-based advice is right for blue/HIGH and
  orange/LOW objects and wrong for the others. Advice in the first 8 episodes (as in the
  paper's Fig. 5(e)); the robot then continues on its own for 12 episodes, learning with its
  shared-control policy between Q(s, a) and H(s, a).
task: sorting
default_variant: lunaa-cr
boxes:
  - {id: 1, label: blue, colour: blue}
  - {id: 2, label: orange, colour: orange}
correct_box: {HIGH: 1, LOW: 2}
objects:
  - {id: blue-1, colour: blue, filling: opaque, weight: HIGH, mass_kg: 1.0}
  - {id: blue-2, colour: blue, filling: opaque, weight: LOW, mass_kg: 0.2}
  - {id: blue-3, colour: blue, filling: opaque, weight: HIGH, mass_kg: 1.0}
  - {id: blue-4, colour: blue, filling: opaque, weight: LOW, mass_kg: 0.2}
  - {id: orange-1, colour: orange, filling: opaque, weight: LOW, mass_kg: 0.2}
  - {id: orange-2, colour: orange, filling: opaque, weight: HIGH, mass_kg: 1.0}
  - {id: orange-3, colour: orange, filling: opaque, weight: LOW, mass_kg: 0.2}
  - {id: orange-4, colour: orange, filling: opaque, weight: HIGH, mass_kg: 1.0}
runs:
  - name: advice
    episodes: [blue-1, orange-1, orange-2, blue-2, blue-3, orange-4, blue-4, orange-3]
  - name: robot-alone
    episodes: [blue-1, orange-1, orange-2, blue-2, blue-3, orange-4, blue-4, orange-3,
               blue-1, orange-1, orange-2, blue-2]
    instructions: "The robot now continues on its own. Please watch."
advice:
  episodes: 8
  timeout_ms: null  # the paper awaits advice: "take the time you need"
feedback_after_episode: true
may_reject_advice: false
max_steps_per_episode: 10
weight_threshold_kg: 0.6
# Each action shown as motion (4 pictures) over at least 1 s, so a person can follow the robot,
# the robot-alone run above all.
motion: {action_pace_s: 1.0, frames: 4}
instructions: |
  Please help the robot sort the blue and orange objects into the boxes.
  At every step the tablet shows what the robot can do next. Tap the action you think the
  robot should take. There is no right or wrong speed: take the time you need.
  After each object you will see whether it was sorted correctly.
