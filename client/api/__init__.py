"""nbvh.client.api: the Python API client of the compression service (gRPC), sync and async.

>>> from nbvh.client import Client
>>> with Client("localhost:50051", token="nbvh_...") as c:
...     job = c.submit("chair.glb", preset="fast")
...     job = c.wait(job.id, on_event=print)
...     c.download(job.id, "chair.nbvh")
"""

from .async_client import AsyncClient
from .errors import ApiError
from .settings import ClientSettings
from .sync_client import Client

__all__ = ["ApiError", "AsyncClient", "Client", "ClientSettings"]
