"""Start a model from another's weights where the architectures share them (pora-occupancy/2 from /1).

The encoder and the decoder's body (every layer of `Generator.up` but the output layer) are
copied where names and shapes agree; the output layer, the prior gain, the drivable weight, the
per-step biases and the gate stay at their initial values. For a gated decoder those are zero,
so the started model still returns its prior exactly (tested): it inherits /1's features of the
scene, not /1's departures from its (other) prior.
"""

from __future__ import annotations

import torch

from service.occupancy.networks import OccupancyNet

__all__ = ["transfer_weights"]


def _output_layer(net: OccupancyNet) -> str:
    convs = [n for n, m in net.generator.up.named_children() if isinstance(m, torch.nn.Conv2d)]
    return f"generator.up.{convs[-1]}."


def transfer_weights(net: OccupancyNet, source: dict[str, torch.Tensor]) -> list[str]:
    """Copy the shared tensors of `source` into `net` in place; returns the names copied."""
    own = net.state_dict()
    skip = _output_layer(net)
    taken = []
    for name, t in source.items():
        body = name.startswith("encoder.") or (name.startswith("generator.up.") and not name.startswith(skip))
        if body and name in own and own[name].shape == t.shape:
            own[name] = t.clone()
            taken.append(name)
    net.load_state_dict(own)
    return taken
