"""The building blocks every MAP-propagation algorithm shares: the math, the backends, the optimizer,
traces, buffers and the policy."""
