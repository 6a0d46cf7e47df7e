"""SequenceAgent against hand-written references: the original's masked loss, an Adam step
computed by hand, NaN gradients replaced by 0 and counted, accumulation = mean of micro-batch
gradients, token metrics counted in numpy loops."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from robotics_transformer import specs
from robotics_transformer.sequence_agent import sequence_agent as sa
import baseline_testing
from fake_network import TOKENS_PER_IMAGE, FakeNetwork

B, T, H, W = 4, 6, 8, 10


def make_batch(seed=0, batch=B):
  rng = np.random.default_rng(seed)
  actions = {}
  for key, spec in specs.rt1_action_spec().items():
    if spec.is_discrete:
      actions[key] = np.eye(3, dtype=np.int32)[rng.integers(0, 3, (batch, T))]
    else:
      actions[key] = rng.uniform(spec.minimum, spec.maximum,
                                 (batch, T, *spec.shape)).astype(np.float32)
  pad = np.ones((batch, T), bool)
  pad[0, :2] = False
  loss_mask = np.ones((batch,), np.float32)
  loss_mask[1] = 0.0
  return {
      "observation": {
          "image": rng.integers(0, 256, (batch, T, H, W, 3), dtype=np.uint8),
          "natural_language_embedding": rng.normal(size=(batch, T, 512)).astype(np.float32)},
      "action": actions, "pad_mask": pad, "loss_mask": loss_mask,
  }


def init_variables(network, batch):
  return network.init({"params": jax.random.PRNGKey(0)}, batch["observation"],
                      batch["action"], train=False)


def reference_loss(network, params, batch_stats, batch):
  """The original agent's loss written out from the logits (no agent code)."""
  out, _ = network.apply({"params": params, "batch_stats": batch_stats}, batch["observation"],
                         batch["action"], train=True, mutable=["batch_stats"])
  logp = jax.nn.log_softmax(out["action_logits"], axis=-1)
  labels = out["action_labels"]
  ce = -jnp.take_along_axis(logp, labels[..., None], axis=-1)[..., 0]  # [B, T, A]
  b, t, a = labels.shape
  per_step = jnp.mean(ce, -1) / (b * t * (TOKENS_PER_IMAGE + a))
  valid = jnp.asarray(batch["pad_mask"], jnp.float32) * jnp.asarray(batch["loss_mask"])[:, None]
  return jnp.sum(per_step * valid) / (b * t)


def test_agent_loss_formula():
  rng = np.random.default_rng(1)
  loss = rng.uniform(size=(3, 4)).astype(np.float32)
  pad = rng.uniform(size=(3, 4)) > 0.3
  mask = np.array([1.0, 0.0, 1.0], np.float32)
  expected = sum(loss[b, t] for b in range(3) for t in range(4) if pad[b, t] and mask[b]) / 12
  np.testing.assert_allclose(sa.agent_loss(loss, pad, mask), expected, rtol=1e-6)


def _reference_per_target(logits, labels, weights):
  """Mean cross-entropy over the (b, t, token) targets of non-zero weight, in numpy float64."""
  logits = np.asarray(logits, np.float64)
  logp = logits - np.log(np.sum(np.exp(logits - logits.max(-1, keepdims=True)), -1,
                                keepdims=True)) - logits.max(-1, keepdims=True)
  total, count = 0.0, 0
  for b, t, k in np.ndindex(labels.shape):
    if weights[b, t]:
      total += -logp[b, t, k, labels[b, t, k]]
      count += 1
  return total / count


def test_per_target_loss_is_the_mean_ce_over_supervised_tokens():
  network = FakeNetwork(dropout_rate=0.0)
  batch = make_batch()
  variables = init_variables(network, batch)
  out = network.apply(variables, batch["observation"], batch["action"], train=False)
  weights = np.asarray(sa.loss_weights(batch["pad_mask"], batch["loss_mask"]))
  expected = _reference_per_target(out["action_logits"], np.asarray(out["action_labels"]),
                                   weights)
  got = sa.optimised_loss(out, batch["pad_mask"], batch["loss_mask"], "per_target")
  np.testing.assert_allclose(got, expected, rtol=1e-5)
  # The original divides the same cross-entropy by B * T * tokens_per_step (and by B * T).
  a = out["action_labels"].shape[-1]
  original = sa.optimised_loss(out, batch["pad_mask"], batch["loss_mask"], "original")
  np.testing.assert_allclose(
      original * (B * T) ** 2 * (TOKENS_PER_IMAGE + a) / weights.sum(), expected, rtol=1e-5)


def test_per_target_loss_does_not_depend_on_the_batch_size():
  network = FakeNetwork(dropout_rate=0.0)
  batch = make_batch()
  variables = init_variables(network, batch)
  double = jax.tree_util.tree_map(lambda x: np.concatenate([x, x]), batch)
  losses = {}
  for name, data in (("single", batch), ("double", double)):
    out = network.apply(variables, data["observation"], data["action"], train=False)
    losses[name] = {n: float(sa.optimised_loss(out, data["pad_mask"], data["loss_mask"], n))
                    for n in sa.LOSS_NORMALIZATIONS}
  assert losses["double"]["per_target"] == pytest.approx(losses["single"]["per_target"],
                                                         rel=1e-5)
  # The original's shrinks with the batch: CE / (B * T * 19) per window, then a mean.
  assert losses["double"]["original"] == pytest.approx(losses["single"]["original"] / 2,
                                                       rel=1e-5)


def test_per_target_loss_of_a_continuous_head_and_of_an_empty_batch():
  action_loss = np.array([[1.0, 2.0], [3.0, 4.0]], np.float32)
  pad = np.array([[True, False], [True, True]])
  mask = np.array([1.0, 1.0], np.float32)
  got = sa.optimised_loss({"action_loss": action_loss}, pad, mask, "per_target")
  assert float(got) == pytest.approx((1.0 + 3.0 + 4.0) / 3)
  none = sa.optimised_loss({"action_loss": action_loss}, pad, np.zeros(2, np.float32),
                           "per_target")
  assert float(none) == 0.0


def test_unknown_loss_normalization_is_refused():
  with pytest.raises(ValueError, match="loss_normalization"):
    sa.SequenceAgent(FakeNetwork(), optax.sgd(1.0), optax.constant_schedule(1.0),
                     loss_normalization="mean")


def test_zero_nonfinite():
  grads = {"a": jnp.array([1.0, jnp.nan, 3.0]), "b": {"c": jnp.array([[jnp.inf, -jnp.inf]])}}
  clean, count = sa.zero_nonfinite(grads)
  np.testing.assert_array_equal(clean["a"], [1.0, 0.0, 3.0])
  np.testing.assert_array_equal(clean["b"]["c"], [[0.0, 0.0]])
  assert int(count) == 3


def test_train_step_equals_hand_adam():
  network = FakeNetwork(dropout_rate=0.0)
  batch = make_batch()
  variables = init_variables(network, batch)
  lr, b1, b2, eps = 1e-2, 0.9, 0.999, 1e-7
  tx = optax.adam(lr, b1=b1, b2=b2, eps=eps)
  agent = sa.SequenceAgent(network, tx, optax.constant_schedule(lr))
  state = agent.init_state(variables, jax.random.PRNGKey(3))
  new_state, metrics = jax.jit(agent.train_step)(state, batch)

  loss, grads = jax.value_and_grad(reference_loss, argnums=1)(
      network, variables["params"], variables["batch_stats"], batch)
  expected = jax.tree_util.tree_map(
      lambda p, g: p - lr * ((1 - b1) * g / (1 - b1)) /
      (jnp.sqrt((1 - b2) * g * g / (1 - b2)) + eps), variables["params"], grads)
  # atol: the Dense bias before BatchNorm has a true gradient of 0; Adam turns its float
  # rounding noise (~1e-12) into updates up to lr * noise / eps ~ 1e-6.
  jax.tree_util.tree_map(lambda a, e: np.testing.assert_allclose(a, e, rtol=1e-5, atol=2e-6),
                         new_state.params, expected)
  summary = sa.summarize(metrics)
  np.testing.assert_allclose(summary["loss"], loss, rtol=1e-5)
  assert summary["nonfinite_grads"] == 0 and int(new_state.step) == 1
  np.testing.assert_allclose(summary["learning_rate"], lr)
  # BatchNorm statistics moved (training mode), and were returned in the state.
  assert not np.allclose(new_state.batch_stats["BatchNorm_0"]["mean"],
                         variables["batch_stats"]["BatchNorm_0"]["mean"])


def test_nan_gradient_is_zeroed_and_counted():
  batch = make_batch()
  clean_net = FakeNetwork(dropout_rate=0.0)
  nan_net = FakeNetwork(dropout_rate=0.0, nan_gradient=True)
  variables = init_variables(nan_net, batch)
  assert "p" in variables["params"]
  clean_vars = {"params": {k: v for k, v in variables["params"].items() if k != "p"},
                "batch_stats": variables["batch_stats"]}
  tx = optax.sgd(0.5)
  results = []
  for net, v in ((nan_net, variables), (clean_net, clean_vars)):
    agent = sa.SequenceAgent(net, tx, optax.constant_schedule(0.5))
    state = agent.init_state(v, jax.random.PRNGKey(0))
    results.append(jax.jit(agent.train_step)(state, batch))
  (nan_state, nan_metrics), (clean_state, _) = results
  assert sa.summarize(nan_metrics)["nonfinite_grads"] == 1
  assert float(nan_state.params["p"]) == 0.0  # its NaN gradient became 0
  for key in clean_state.params:  # every other parameter took the normal step
    jax.tree_util.tree_map(np.testing.assert_allclose, nan_state.params[key],
                           clean_state.params[key])
  assert np.isfinite(sa.summarize(nan_metrics)["grad_norm"])


def test_accumulation_is_mean_of_microbatch_gradients():
  network = FakeNetwork(dropout_rate=0.0)
  batch = make_batch(batch=4)
  variables = init_variables(network, batch)
  tx = optax.sgd(1.0)
  agent = sa.SequenceAgent(network, tx, optax.constant_schedule(1.0), accumulation_steps=2)
  state = agent.init_state(variables, jax.random.PRNGKey(0))
  new_state, metrics = jax.jit(agent.train_step)(state, batch)

  params, stats = variables["params"], variables["batch_stats"]
  grads, losses = [], []
  for i in range(2):  # micro-batch i = windows i, i + 2 (strided)
    micro = jax.tree_util.tree_map(lambda x, i=i: np.asarray(x)[i::2], batch)
    loss, g = jax.value_and_grad(reference_loss, argnums=1)(network, params, stats, micro)
    _, upd = network.apply({"params": params, "batch_stats": stats}, micro["observation"],
                           micro["action"], train=True, mutable=["batch_stats"])
    stats = upd["batch_stats"]
    grads.append(g)
    losses.append(loss)
  expected = jax.tree_util.tree_map(lambda p, g0, g1: p - (g0 + g1) / 2, params, *grads)
  jax.tree_util.tree_map(lambda a, e: np.testing.assert_allclose(a, e, rtol=1e-5, atol=1e-7),
                         new_state.params, expected)
  jax.tree_util.tree_map(lambda a, e: np.testing.assert_allclose(a, e, rtol=1e-5, atol=1e-8),
                         new_state.batch_stats, stats)
  np.testing.assert_allclose(sa.summarize(metrics)["loss"], np.mean(losses), rtol=1e-5)


def test_token_metrics_against_loops():
  rng = np.random.default_rng(0)
  b, t, v = 3, 2, 5
  tokenizer = FakeNetwork(vocab_size=v).action_tokenizer
  a = tokenizer.tokens_per_action
  logits = rng.normal(size=(b, t, a, v)).astype(np.float32)
  labels = rng.integers(0, v, (b, t, a)).astype(np.int32)
  predicted = np.where(rng.uniform(size=labels.shape) < 0.5, labels,
                       rng.integers(0, v, labels.shape)).astype(np.int32)
  weights = np.array([[1, 1], [0, 1], [1, 0]], np.float32)
  outputs = {"action_logits": logits, "action_labels": labels, "predicted_tokens": predicted}
  slices = tokenizer.token_slices()
  got = sa.summarize(sa.token_metrics(outputs, jnp.asarray(weights), slices))

  def accuracy(select):
    hits = [predicted[i, j, k] == labels[i, j, k] for i in range(b) for j in range(t)
            for k in range(a) if weights[i, j] and select(j, k)]
    return np.mean(hits)

  np.testing.assert_allclose(got["accuracy"], accuracy(lambda j, k: True))
  for j in range(t):
    np.testing.assert_allclose(got[f"accuracy/step_{j}"], accuracy(lambda jj, k, j=j: jj == j))
  for key, sl in slices.items():
    np.testing.assert_allclose(got[f"accuracy/{key}"],
                               accuracy(lambda j, k, sl=sl: sl.start <= k < sl.stop))
  for key, sl in slices.items():  # mean |predicted - label| in bins, weighted targets only
    misses = [abs(int(predicted[i, j, k]) - int(labels[i, j, k])) for i in range(b)
              for j in range(t) for k in range(sl.start, sl.stop) if weights[i, j]]
    np.testing.assert_allclose(got[f"bin_error/{key}"], np.mean(misses), rtol=1e-6)
  log_z = np.log(np.sum(np.exp(logits.astype(np.float64)), -1))
  ce = [log_z[i, j, k] - logits[i, j, k, labels[i, j, k]] for i in range(b) for j in range(t)
        for k in range(a) if weights[i, j]]
  np.testing.assert_allclose(got["cross_entropy"], np.mean(ce), rtol=1e-5)
  assert set(slices) == set(specs.RT1_ACTION_ORDER)


def test_eval_step_is_deterministic_and_masked():
  network = FakeNetwork()
  batch = make_batch()
  variables = init_variables(network, batch)
  agent = sa.SequenceAgent(network, optax.adam(1e-3), optax.constant_schedule(1e-3))
  state = agent.init_state(variables, jax.random.PRNGKey(0))
  m1 = sa.summarize(jax.jit(agent.eval_step)(state, batch))
  m2 = sa.summarize(jax.jit(agent.eval_step)(state, batch))
  assert m1 == m2
  out = network.apply(variables, batch["observation"], batch["action"], train=False)
  expected = sa.agent_loss(out["action_loss"], batch["pad_mask"], batch["loss_mask"])
  np.testing.assert_allclose(m1["loss"], expected, rtol=1e-6)
  # Windows 1 (loss_mask 0) and the padded frames of window 0 are not counted.
  assert sa.token_metrics(out, sa.loss_weights(batch["pad_mask"], batch["loss_mask"]),
                          network.action_tokenizer.token_slices())["accuracy"][1] == (
                              (B * T - T - 2) * 11)


def test_free_eval_step_needs_no_optimiser():
  network = FakeNetwork()
  batch = make_batch()
  variables = init_variables(network, batch)
  out = network.apply(variables, batch["observation"], batch["action"], train=False)
  # Reference in numpy: weights pad_mask * loss_mask; windows 1 and frames 0-1 of window 0 out.
  w = (batch["pad_mask"] * batch["loss_mask"][:, None])[:, :, None]
  w = np.broadcast_to(w, np.shape(out["action_labels"])).astype(np.float64)
  labels, logits = np.asarray(out["action_labels"]), np.asarray(out["action_logits"], np.float64)
  log_p = logits - logits.max(-1, keepdims=True)
  log_p -= np.log(np.exp(log_p).sum(-1, keepdims=True))
  ce = -np.take_along_axis(log_p, labels[..., None], -1)[..., 0]
  correct = (np.asarray(out["predicted_tokens"]) == labels)
  for normalization in ("original", "per_target"):
    step = jax.jit(lambda v, b, n=normalization: sa.eval_step(network, v, b, n))
    m = sa.summarize(step(variables, batch))
    assert m["accuracy"] == pytest.approx(np.sum(correct * w) / np.sum(w), rel=1e-6)
    assert m["cross_entropy"] == pytest.approx(np.sum(ce * w) / np.sum(w), rel=1e-5)
    loss = (np.sum(ce * w) / np.sum(w) if normalization == "per_target" else np.mean(
        np.asarray(out["action_loss"], np.float64) * w[..., 0]))
    assert m["loss"] == pytest.approx(loss, rel=1e-5)
  with pytest.raises(ValueError, match="loss_normalization: expected one of"):
    sa.eval_step(network, variables, batch, "mean")


def test_add_metrics_and_errors():
  a = {"x": jnp.array([1.0, 2.0])}
  assert sa.summarize(sa.add_metrics(sa.add_metrics(None, a), a))["x"] == 0.5
  with pytest.raises(ValueError, match="metric names differ"):
    sa.add_metrics(a, {"y": jnp.array([1.0, 1.0])})
  with pytest.raises(ValueError, match="accumulation_steps"):
    sa.SequenceAgent(FakeNetwork(), optax.sgd(1.0), optax.constant_schedule(1.0),
                     accumulation_steps=0)
  with pytest.raises(ValueError, match="not divisible"):
    sa.split_microbatches({"x": jnp.zeros((3, 2))}, 2)


def _assert_trees_equal(a, b):
  jax.tree_util.tree_map(np.testing.assert_array_equal, a, b)


@pytest.mark.parametrize("where", ["embedding", "action"])
@pytest.mark.parametrize("accumulation_steps", [1, 2])
def test_step_with_a_nonfinite_input_is_skipped_and_counted(where, accumulation_steps):
  # One NaN value: without the guard the forward pass stores NaN BatchNorm statistics (the
  # gradients are zeroed, the statistics were not), so inference returns NaN afterwards.
  network = FakeNetwork(dropout_rate=0.0)
  batch = make_batch()
  variables = init_variables(network, batch)
  bad = jax.tree_util.tree_map(np.array, batch)
  if where == "embedding":
    bad["observation"]["natural_language_embedding"][2, 3, 1] = np.nan
  else:
    bad["action"]["world_vector"][1, 4, 0] = np.inf
  tx = optax.sgd(0.5)
  agent = sa.SequenceAgent(network, tx, optax.constant_schedule(0.5),
                           accumulation_steps=accumulation_steps)
  state = agent.init_state(variables, jax.random.PRNGKey(0))
  step = jax.jit(agent.train_step)
  skipped, metrics = step(state, bad)
  summary = sa.summarize(metrics)
  assert summary["nonfinite_steps"] == 1.0
  assert int(skipped.step) == 1  # the data order and rng stream move on
  _assert_trees_equal(skipped.params, state.params)
  _assert_trees_equal(skipped.batch_stats, state.batch_stats)
  _assert_trees_equal(skipped.opt_state, state.opt_state)
  # The skipped step's loss and accuracies are left out of the metrics (count 0).
  assert float(metrics["loss"][1]) == 0.0 and float(metrics["accuracy"][1]) == 0.0
  # A clean step afterwards equals a clean step from the initial state (sgd, no dropout).
  after, clean_metrics = step(skipped, batch)
  expected, _ = step(state, batch)
  jax.tree_util.tree_map(lambda a, e: np.testing.assert_allclose(a, e, rtol=1e-6),
                         after.params, expected.params)
  jax.tree_util.tree_map(lambda a, e: np.testing.assert_allclose(a, e, rtol=1e-6),
                         after.batch_stats, expected.batch_stats)
  assert sa.summarize(clean_metrics)["nonfinite_steps"] == 0.0
  leaves = jax.tree_util.tree_leaves(after.batch_stats)
  assert leaves and all(np.all(np.isfinite(x)) for x in leaves)


def _small_batch(row, seed=0):
  """A small network of ``row`` (baseline_testing), random variables, and a batch of three
  two-frame windows: window 1's first frame padded, window 2 out of the loss."""
  network, m = baseline_testing.small_network(row)
  variables = baseline_testing.random_variables(network, m, seed, bias_low_bins=True)
  obs, actions = baseline_testing.random_inputs(m, 3, baseline_testing.FRAMES, seed)
  batch = {"observation": obs, "action": actions,
           "pad_mask": jnp.asarray([[True, True], [False, True], [True, True]]),
           "loss_mask": jnp.asarray([1.0, 1.0, 0.0])}
  return network, variables, batch


def _with_last_labels(batch, tokens):
  """``batch`` whose last frame's actions tokenize to ``tokens`` [3, 4], except window 1's
  first world_vector token, moved one bin: 4 + 3 of the 8 weighted tokens right."""
  tokens = np.array(tokens)
  tokens[1, 1] = tokens[1, 1] + 1 if tokens[1, 1] < 255 else tokens[1, 1] - 1
  last = baseline_testing.actions_from_tokens(tokens)
  actions = {k: batch["action"][k].at[:, -1].set(last[k]) for k in batch["action"]}
  return {**batch, "action": actions}


@pytest.mark.parametrize("row", ["rt1", "autoregressive_actions", "gato", "bcz"])
def test_fed_back_accuracy_scores_the_closed_loop_decoding(row):
  network, variables, batch = _small_batch(row)
  # Reference: the deployed loop, frame by frame from an empty state, each step's own tokens
  # kept in the state (what SequencePolicy.step does).
  state = network.initial_state(3)
  for t in range(baseline_testing.FRAMES):
    frame = {k: batch["observation"][k][:, t] for k in ("image", "natural_language_embedding")}
    _, state, aux = network.apply(variables, frame, state, method="infer_step")
  batch = _with_last_labels(batch, aux["action_tokens"])
  step = jax.jit(lambda v, b: sa.fed_back_metrics(network, v, b))
  assert sa.summarize(step(variables, batch))["fed_back/accuracy"] == pytest.approx(7 / 8)


@pytest.mark.parametrize("row", ["rt1", "bcz"])
def test_fed_back_equals_teacher_forced_where_actions_are_not_inputs(row):
  # RT-1 zeroes its action tokens and BC-Z takes none: the demo's actions or its own are the
  # same input, so the closed-loop decoding scores what the training call does at frame T-1.
  network, variables, batch = _small_batch(row, seed=1)
  out = network.apply(variables, batch["observation"], batch["action"], train=False)
  batch = _with_last_labels(batch, out["predicted_tokens"][:, -1])
  metrics = sa.summarize(jax.jit(lambda v, b: {**sa.eval_step(network, v, b),
                                               **sa.fed_back_metrics(network, v, b)})(
                                                   variables, batch))
  last = f"accuracy/step_{baseline_testing.FRAMES - 1}"
  assert metrics[last] == pytest.approx(7 / 8)
  assert metrics["fed_back/accuracy"] == pytest.approx(metrics[last])
