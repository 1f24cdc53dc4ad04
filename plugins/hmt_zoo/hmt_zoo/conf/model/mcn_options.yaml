# The MCN with an option head (issue 30, the paper's Figure 2): the same layers as `mcn`, but each output
# is a sigmoid saying "this driving task is available here", trained on the recorded option sets (at a
# fork: the first task of every route the car can still take), so the decision engine sees every route
# as an option; away from forks the option set is the one task and the head acts as the MCN does.
#   python -m hmt_core.train model=mcn_options data.track=fork      (experiment=fork trains it)
name: mcn_options
role: classifier
head: options
input: [6, 94, 168]
layers:
  - {op: normalize}
  - {op: conv2d, out: 24, kernel: 5, stride: 2}
  - {op: conv2d, out: 36, kernel: 5, stride: 2}
  - {op: conv2d, out: 48, kernel: 3, stride: 2}
  - {op: maxpool, kernel: 2}
  - {op: flatten}
  - {op: dropout, p: 0.3}
  - {op: linear, out: tasks}
