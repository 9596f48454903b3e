"""Motion policies: (action name, labelled fused cloud) -> up to 5 key poses.

`GeometricPolicy` computes motion primitives from the cloud; the learned ONNX policy plugs into
the same `gondola_rt.interfaces.Policy` protocol. Both raise `GroundingError` when the cloud lacks
the points an action needs, which the loop answers with a re-plan (then a safe stop).

A policy may also implement the optional `PolicyFeedback` hooks; the loop calls them when present
(a stateless learned policy needs none of them).
"""

from gondola_rt.policy.geometric import GeometricPolicy, PrimitiveParams
from gondola_rt.policy.protocol import GroundingError, PolicyFeedback

__all__ = ["GeometricPolicy", "GroundingError", "PolicyFeedback", "PrimitiveParams"]
