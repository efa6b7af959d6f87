"""What every rerun recording of SPARC Stream shares: the application id and heat maps.

The sim (``sim_client.recording``), the server (``server.recording``) and
`sparc demo --rerun` each write their own part under this application id; the
timeline ``obs_seq`` lines their entities up when the parts are opened together.
rerun and matplotlib are the optional ``viz`` extra, imported only when used.
"""

from __future__ import annotations

import numpy as np

APPLICATION_ID = "sparc-stream"


def heat(values: np.ndarray, vmax: float | None = None) -> np.ndarray:
    """A 2-D array as an RGB uint8 heat map (matplotlib's inferno), 0..vmax."""
    from matplotlib import colormaps

    vmax = float(values.max()) if vmax is None else vmax
    scaled = np.clip(values / vmax, 0.0, 1.0) if vmax > 0 else np.zeros_like(values)
    return (colormaps["inferno"](scaled)[..., :3] * 255).astype(np.uint8)
