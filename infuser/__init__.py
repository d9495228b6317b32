"""infuser: hybrid continuous-time robot policies with multi-rate sensor fusion."""

from .checkpoint import CheckpointError as CheckpointError
from .config import ActionSpec as ActionSpec
from .config import EncoderConfig as EncoderConfig
from .config import NDPConfig as NDPConfig
from .config import PolicyConfig as PolicyConfig
from .config import policy_preset as policy_preset
from .controller import Controller as Controller
from .ensemble import load_policy as load_policy
from .ensemble import member as member
from .interpolation import PiecewisePath as PiecewisePath
from .interpolation import interval_path as interval_path
from .interpolation import window_paths as window_paths
from .loss import batch_loss as batch_loss
from .loss import window_loss as window_loss
from .normalise import Normaliser as Normaliser
from .policies import MASB as MASB
from .policies import NDP as NDP
from .policies import SB as SB
from .policies import AbstractPolicy as AbstractPolicy
from .policies import InFuser as InFuser
from .policies import flow as flow
from .policies import make_policy as make_policy
from .policies import online_restart as online_restart
from .policies import online_start as online_start
from .policies import online_step as online_step
from .solvers import RK4 as RK4
from .streams import Episode as Episode
from .streams import Stream as Stream
from .streams import Windows as Windows
from .streams import make_windows as make_windows
from .train import TrainConfig as TrainConfig
from .train import train as train

__version__ = "0.1.0"
