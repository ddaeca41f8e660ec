"""Python client of the lanet trajectory-forecasting service.

::

    import numpy as np
    from lanet_client import Agents, Client, Map, Scene

    road = Map()
    lane = road.add_centerline([[0, 0], [100, 0]])
    agents = Agents(ids=["ego"], positions=np.stack([np.arange(50) * 1.0, np.zeros(50)], -1)[None])
    with Client("127.0.0.1:50051", timeout=5) as client:
        forecast = client.predict(Scene(agents, map=road))
        forecast.trajectories   # [agents, K, 60, 2], global frame
        forecast.probabilities  # [agents, K]
"""

from lanet_client.client import Client, StreamSession
from lanet_client.errors import (
    Cancelled,
    DeadlineExceeded,
    Internal,
    InvalidArgument,
    LanetError,
    NotFound,
    ResourceExhausted,
    Unavailable,
)
from lanet_client.forecast import Forecast, ModelInfo, Timings
from lanet_client.scene import HISTORY_STEPS, Agents, Map, Scene

__version__ = "0.1.0"

__all__ = [
    "Agents",
    "Cancelled",
    "Client",
    "DeadlineExceeded",
    "Forecast",
    "HISTORY_STEPS",
    "Internal",
    "InvalidArgument",
    "LanetError",
    "Map",
    "ModelInfo",
    "NotFound",
    "ResourceExhausted",
    "Scene",
    "StreamSession",
    "Timings",
    "Unavailable",
]
