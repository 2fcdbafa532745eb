"""Training: state, jitted steps, checkpoints, evaluation and the loop."""
from .checkpoint import Checkpointer, load_checkpoint, save_params  # noqa: F401
from .evaluate import evaluate, format_table, summarize, summary_json  # noqa: F401
from .loop import ArrayBatchSource, NonFiniteLossError, make_mesh, shard_batch, train, warm_start  # noqa: F401
from .state import TrainState, create_state, make_optimizers  # noqa: F401
from .step import disc_step, eval_loss, gen_step, make_train_step, train_step  # noqa: F401
from .export import attach_object_pose  # noqa: F401
