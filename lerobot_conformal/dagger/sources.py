"""Who labelled a deployment step (the dataset's `query_source` column)."""

from enum import IntEnum


class QuerySource(IntEnum):
    NONE = 0  # nobody: the robot acted on its own
    ROBOT = 1  # the robot asked (its gate's coin)
    HUMAN = 2  # the human stepped in on their own (the p_h coin)
