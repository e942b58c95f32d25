"""What every pose estimator shares, below the models: the inputs and results (:mod:`.results`) and the
interface the node, the tracker and the command-line tools use (:mod:`.interface`). The models themselves
are ``megapose_core.inference`` (the MegaPose networks) and ``megapose_core.geometric`` (training-free,
RGB-D); ``megapose_core.estimators`` chooses one by name."""
