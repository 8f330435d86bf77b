# The deliberate bugs of benchmarks.mutants, one literal text replacement each (python -m benchmarks.mutants).
- description: kernel forward sample uses layer 1's noise std for every hidden layer
  path: sb3_mapprop/common/kernel.py
  old: sd = np.float32(stds[layer])
  new: sd = np.float32(stds[0])
- description: kernel Gaussian output noise std set to the variance
  path: sb3_mapprop/common/kernel.py
  old: self._out_std = np.sqrt(self.out_var)
  new: self._out_std = self.out_var.copy()
- description: kernel trace step drops the mean over envs
  path: sb3_mapprop/common/kernel.py
  old: inv_env = _F1 / np.float32(n_env)
  new: inv_env = _F1
- description: 'compiled step: traces reset at every rollout, not only at episode starts'
  path: sb3_mapprop/common/optim.py
  old: decay[e] = decay_rate * (np.float32(1.0) - starts[t, e])
  new: decay[e] = decay_rate * (np.float32(1.0) - starts[t, e]) * (t > 0)
- description: compiled learner ignores critic_rule
  path: sb3_mapprop/common/backends/compiled.py
  old: reference = settings.critic_rule == "reference"
  new: reference = False
- description: compiled learner ignores n_settle_steps
  path: sb3_mapprop/common/backends/compiled.py
  old: self._constants = (settings.n_settle_steps, reference,
  new: self._constants = (20, reference,
- description: compiled learner ignores gamma
  path: sb3_mapprop/common/backends/compiled.py
  old: np.float32(settings.gamma), np.float32(settings.gamma * settings.gae_lambda), frac,
  new: np.float32(0.98), np.float32(settings.gamma * settings.gae_lambda), frac,
- description: compiled learner ignores gae_lambda
  path: sb3_mapprop/common/backends/compiled.py
  old: np.float32(settings.gamma * settings.gae_lambda), frac,
  new: np.float32(settings.gamma * 0.95), frac,
- description: compiled learner ignores the critic's settle step sizes
  path: sb3_mapprop/common/backends/compiled.py
  old: c.step_array(settings.step_sizes["critic"])
  new: c.step_array([0.5 * v for v in c.variances[:-1]])
- description: compiled learner keeps stale Adam arguments after load_state_dict
  path: sb3_mapprop/common/backends/compiled.py
  old: 'if self.adam_args is None or self.adam_state is not optimizer.state:'
  new: 'if self.adam_args is None:'
- description: 'generic learner: the non-finite guard is off'
  path: sb3_mapprop/common/backends/base.py
  old: 'if not math.isfinite(sum(listed)) and not np.isfinite(squares).all():'
  new: 'if False:'
- description: torch backend's mean over envs dropped
  path: sb3_mapprop/common/traces.py
  old: scaled = delta / self.n_envs
  new: scaled = delta
- description: torch backend ignores settle noise
  path: sb3_mapprop/common/backends/torch.py
  old: noise=None if noise is None else self._tensor(noise)
  new: noise=None
- description: the paper's critic coefficient has the wrong sign
  path: sb3_mapprop/common/coagent.py
  old: return output - mean_before
  new: return mean_before - output
- description: the pending forward sample H_t is not reused
  path: sb3_mapprop/mapprop/mapprop.py
  old: 'return self._pending[1]'
  new: 'return self.policy.sample(obs)'
- description: truncated episodes not bootstrapped
  path: sb3_mapprop/common/base_class.py
  old: rewards[idx] += self.gamma * self.policy.sample(terminal_obs).values[0]
  new: rewards[idx] += 0.0 * self.policy.sample(terminal_obs).values[0]
- description: critic_rule left out of the save
  path: sb3_mapprop/mapprop/mapprop.py
  old: '"_residual_sums", "_online_settings"'
  new: '"_residual_sums", "_online_settings", "critic_rule"'
- description: noise_sample_freq left out of the save
  path: sb3_mapprop/mapprop/mapprop.py
  old: '"_residual_sums", "_online_settings"'
  new: '"_residual_sums", "_online_settings", "noise_sample_freq"'
- description: the sampler's state is not saved
  path: sb3_mapprop/common/base_class.py
  old: self._sampler_state = self.policy._rng.bit_generator.state
  new: self._sampler_state = None
- description: learning-rate annealing never progresses
  path: sb3_mapprop/common/base_class.py
  old: return min(1.0, self.num_timesteps / self.n_envs / self.lr_anneal_steps)
  new: return min(0.0, self.num_timesteps / self.n_envs / self.lr_anneal_steps)
- description: a schedule turning negative is not refused
  path: sb3_mapprop/common/base_class.py
  old: 'if not 0.0 <= base < math.inf:  # also NaN'
  new: 'if False:'
- description: a truncated episode's final observation is not checked
  path: sb3_mapprop/common/base_class.py
  old: '                check_terminal_observation(terminal, idx)

    '
  new: ''
- description: a numeric string is not converted
  path: sb3_mapprop/common/utils.py
  old: "            return float(value)\n        except ValueError:"
  new: "            return value\n        except ValueError:"
- description: learn's log rate ignores the number of envs
  path: sb3_mapprop/common/base_class.py
  old: round(LOG_EVERY / (self.n_steps * self.n_envs))
  new: round(LOG_EVERY / self.n_steps)
- description: default settle step a quarter of the variance, not a half
  path: sb3_mapprop/common/defaults.py
  old: SETTLE_STEP_FRACTION = 0.5
  new: SETTLE_STEP_FRACTION = 0.25
- description: 'async: the episode''s last TD error reaches only the output layers'
  path: sb3_mapprop/async_mapprop/async_mapprop.py
  old: backend.async_deliver(name, deltas, dones, self.traces, events[name], "all", run.units[name])
  new: backend.async_deliver(name, deltas, dones, self.traces, events[name], "output", run.units[name])
- description: 'async: the units are not reset at an episode''s end'
  path: sb3_mapprop/async_mapprop/async_mapprop.py
  old: "        run.reset(dones)\n        self.traces.reset(np.flatnonzero(dones))"
  new: '        self.traces.reset(np.flatnonzero(dones))'
- description: 'async: no fresh state when SB3 resets the env'
  path: sb3_mapprop/async_mapprop/async_mapprop.py
  old: '        self._reset_started(episode_starts)

    '
  new: ''
- description: 'async: the traces are discounted at every tick whatever async_trace_discount says'
  path: sb3_mapprop/async_mapprop/async_mapprop.py
  old: 'if self.async_trace_discount == "step":'
  new: 'if False:'
- description: 'async policy: predict skips the clamped phase'
  path: sb3_mapprop/async_mapprop/policies.py
  old: 'for clamped in (False, True):'
  new: 'for clamped in (False,):'
- description: zoo sampler ignores its variance ratio
  path: sb3_mapprop/zoo.py
  old: actor_variances=[var1, var1 * ratio, out_var]
  new: actor_variances=[var1, var1, out_var]
- description: zoo sampler's Gaussian head ignores its own variance
  path: sb3_mapprop/zoo.py
  old: out_var = params.pop("out_var", var1 * ratio)
  new: out_var = params.pop("out_var", var1 * ratio) * 0 + var1 * ratio
- description: diagnostics callback's update sign flipped
  path: sb3_mapprop/callbacks.py
  old: weight_updates = [signal.reshape(-1, 1, 1) * gw
  new: weight_updates = [-signal.reshape(-1, 1, 1) * gw
- description: regressor's reward signal has the wrong sign
  path: sb3_mapprop/regression.py
  old: reward = -((output - target) ** 2)
  new: reward = (output - target) ** 2
- description: kernel Gaussian head's signal reads the first unit's variance for every unit
  path: sb3_mapprop/common/kernel.py
  old: sig[n, k] = (action_val[n, k - start] - pot[n, k]) * inv_out_var[k - start]
  new: sig[n, k] = (action_val[n, k - start] - pot[n, k]) * inv_out_var[0]
