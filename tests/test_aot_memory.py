"""AOT memory analysis of the sharded train step (experiments.aot_memory) on 2 forced CPU
devices: the figures exist, and FSDP halves what each device holds of the parameters."""

import pytest

from experiments import aot_memory


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_fsdp_halves_per_device_params_and_xla_sees_the_shards():
    r = aot_memory.run_one("debug", ["fsdp_min_bytes=0"], batch=2, n=2, fsdp=2, timeout=100)
    assert "error" not in r, r.get("error")
    assert r["mesh"] == {"data": 1, "fsdp": 2}
    x, a = r["xla_per_device"], r["analytic"]
    for field in ("argument_size_in_bytes", "output_size_in_bytes", "temp_size_in_bytes"):
        assert x[field] > 0, field
    # The state is donated, so its buffers are reused for the new state.
    assert x["alias_size_in_bytes"] == a["state"]["per_device_bytes"]
    assert x["total_bytes"] > x["argument_size_in_bytes"]
    params = {k: a["trainable"][k] + a["frozen"][k] for k in ("global_bytes", "per_device_bytes")}
    assert params["per_device_bytes"] > 0
    # With no size threshold every array with an even axis is split; scalars and odd-sized
    # leaves stay whole, hence "about" half.
    assert 0.49 < params["per_device_bytes"] / params["global_bytes"] < 0.52
    assert 0.49 < a["opt_state"]["per_device_bytes"] / a["opt_state"]["global_bytes"] < 0.52
    # XLA's input buffers of one device are this device's state and batch shards.
    expected = a["state"]["per_device_bytes"] + a["batch"]["per_device_bytes"]
    assert x["argument_size_in_bytes"] == pytest.approx(expected, rel=0.01)
