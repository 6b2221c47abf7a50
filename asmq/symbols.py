"""The history's alphabet (docs/spec.md §2): the six actions in their fixed order and the marker.

Arrays, enums and files use these codes everywhere; import them from here.
"""

ACTIONS = ("f", "b", "l", "r", "p", "e")
F, B, L, R, P, E = range(6)
N_ACTIONS = len(ACTIONS)
MARKER = 6  # the task marker s_d: appended on a completed task, not an action
