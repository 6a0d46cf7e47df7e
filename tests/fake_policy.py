"""Stand-ins for a policy and its network with the surface ``evaluation.comparison``'s checks
use (image_shape, initial_state, step / step_with_info, network.apply(..., method="infer_step"),
variables), small enough to reason about by hand."""

import numpy as np


class FakeNetwork:
  def __init__(self, offset):
    self.offset = offset

  def apply(self, variables, obs, state, method):
    assert method == "infer_step"
    return {"world_vector": np.full((1, 3), 0.5 + self.offset, np.float32)}, state, {}


class FakePolicy:
  """The policy surface the checks use: image_shape, initial_state, step, network, variables."""

  image_shape = (4, 5, 3)
  variables = {}

  def __init__(self, network_offset=0.0):
    self.network = FakeNetwork(network_offset)
    self.observations = []

  def initial_state(self, batch):
    return np.zeros(batch, np.int32)

  def step(self, state, obs):
    self.observations.append(obs)
    return {"world_vector": np.full((1, 3), 0.5, np.float32)}, state + 1


class TokenNetwork:
  """A two-bin, one-dimension tokenized network: token = argmax(logits), action = token."""

  def __init__(self, logits):
    self.logits = np.asarray(logits, np.float32).reshape(1, 1, 2)

  def apply(self, variables, obs, state, method):
    assert method == "infer_step"
    token = self.logits.argmax(-1).astype(np.int32)
    return ({"gripper": token.astype(np.float32)}, state,
            {"action_logits": self.logits, "action_tokens": token})


class TokenPolicy(FakePolicy):
  """Its own step decodes ``policy_logits`` (as a second compilation of the network would)."""

  def __init__(self, policy_logits, network_logits):
    super().__init__()
    self.network, self.own = TokenNetwork(network_logits), TokenNetwork(policy_logits)

  def step_with_info(self, state, obs):
    return self.own.apply(self.variables, obs, state, method="infer_step")


class WrongDecodePolicy(TokenPolicy):
  """Its logits agree with its network's, but it decodes the other bin (a wrong decoding rule)."""

  def step_with_info(self, state, obs):
    actions, state, info = super().step_with_info(state, obs)
    return ({"gripper": 1.0 - actions["gripper"]}, state,
            dict(info, action_tokens=1 - info["action_tokens"]))
