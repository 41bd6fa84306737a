"""The band weight gradient (adaptation/conv_backward.py) against torch's own convolution backward."""

import copy

import pytest
import torch
from torch import nn

from stereonet_ros.adaptation import conv_backward
from stereonet_ros.adaptation.conv_backward import BandGradientConv2d, eligible, use_band_gradients, weight_gradient
from stereonet_ros.core.fast import to_channels_last
from stereonet_ros.core.model import StereoNet, StereoNetConfig

MEASURED_RULE = conv_backward.pays  # before the fixture below replaces it


@pytest.fixture(autouse=True)
def band_pays(monkeypatch):
    """The band path wherever the module can take it, whatever CPU and thread count run the tests
    (the rule of where it pays has a test of its own); counts the band products computed."""
    calls = []

    def counted(*args, **kwargs):
        calls.append(1)
        return weight_gradient(*args, **kwargs)
    monkeypatch.setattr(conv_backward, "pays", lambda: True)
    monkeypatch.setattr(conv_backward, "weight_gradient", counted)
    return calls


@pytest.mark.parametrize("kernel,dilation,channels,outputs", [(3, 1, 32, 32), (3, 4, 32, 32), (3, 2, 5, 7),
                                                              (5, 1, 3, 8), (1, 1, 4, 6)])
def test_weight_gradient_matches_torch(kernel, dilation, channels, outputs):
    generator = torch.Generator().manual_seed(kernel * 10 + dilation)
    inputs = torch.randn(2, channels, 37, 70, generator=generator).contiguous(memory_format=torch.channels_last)
    grad_output = torch.randn(2, outputs, 37, 70, generator=generator).contiguous(memory_format=torch.channels_last)
    weight = torch.randn(outputs, channels, kernel, kernel, generator=generator)
    pad = dilation * (kernel // 2)
    expected = torch.ops.aten.convolution_backward(grad_output, inputs, weight, None, [1, 1], [pad, pad],
                                                   [dilation, dilation], False, [0, 0], 1, [False, True, False])[1]
    got = weight_gradient(inputs, grad_output, kernel=kernel, dilation=dilation)
    assert got.shape == expected.shape
    torch.testing.assert_close(got, expected, rtol=1e-4, atol=1e-3)


def test_band_module_gradients_and_output_match_torch(monkeypatch):
    monkeypatch.setattr(conv_backward, "MIN_PIXELS", 1)
    torch.manual_seed(0)
    reference = nn.Sequential(nn.Conv2d(4, 32, 3, padding=1), nn.LeakyReLU(0.2),
                              nn.Conv2d(32, 32, 3, padding=2, dilation=2, bias=False), nn.LeakyReLU(0.2),
                              nn.Conv2d(32, 1, 3, padding=1))
    to_channels_last(reference)
    band = copy.deepcopy(reference)
    assert use_band_gradients(band) == 3
    assert all(type(module) is BandGradientConv2d for module in band if isinstance(module, nn.Conv2d))
    inputs = torch.randn(2, 4, 40, 72).contiguous(memory_format=torch.channels_last)
    for network in (reference, band):
        network(inputs.clone().requires_grad_(True)).square().mean().backward()
    for (name, ours), (_, theirs) in zip(band.named_parameters(), reference.named_parameters()):
        torch.testing.assert_close(ours.grad, theirs.grad, rtol=1e-4, atol=1e-6, msg=name)
    with torch.no_grad():
        torch.testing.assert_close(band(inputs), reference(inputs))
    assert band.state_dict().keys() == reference.state_dict().keys()


def test_band_module_input_gradient_matches_torch(monkeypatch):
    monkeypatch.setattr(conv_backward, "MIN_PIXELS", 1)
    conv = nn.Conv2d(8, 16, 3, padding=4, dilation=4).to(memory_format=torch.channels_last)
    band = copy.deepcopy(conv)
    use_band_gradients(band)
    inputs = torch.randn(1, 8, 33, 50).contiguous(memory_format=torch.channels_last)
    grads = []
    for network in (conv, band):
        leaf = inputs.clone().requires_grad_(True)
        network(leaf).sum().backward()
        grads.append(leaf.grad)
    torch.testing.assert_close(grads[1], grads[0])


def test_only_eligible_convolutions_change_and_the_model_trains_alike(monkeypatch, band_pays):
    monkeypatch.setattr(conv_backward, "MIN_PIXELS", 1)
    torch.manual_seed(1)
    model = StereoNet(StereoNetConfig(k=3, refinement_levels=3, max_disparity=48))
    to_channels_last(model)
    band = copy.deepcopy(model)
    count = use_band_gradients(band)
    strided = [m for m in band.modules() if isinstance(m, nn.Conv2d) and m.stride != (1, 1)]
    assert strided and all(type(m) is nn.Conv2d for m in strided)  # the feature net's 5x5 stride-2 stay torch's
    assert count == sum(type(m) is BandGradientConv2d for m in band.modules()) > 0
    left, right = (torch.rand(2, 3, 32, 64).contiguous(memory_format=torch.channels_last) for _ in range(2))
    for network in (model, band):
        network.train()
        outputs = network(left, right)["disparities"]
        sum(level.mean() for level in outputs).backward()
        assert (len(band_pays) > 0) == (network is band)  # the band products ran, in the band model alone
    for (name, ours), (_, theirs) in zip(band.named_parameters(), model.named_parameters()):
        torch.testing.assert_close(ours.grad, theirs.grad, rtol=2e-3, atol=1e-5, msg=name)


def _channels_last(shape, **kwargs):
    return torch.randn(*shape, **kwargs).contiguous(memory_format=torch.channels_last)


# Each case leaves one condition of the band path (CPU, fp32, training with a trainable weight,
# channels-last, no autocast, at least MIN_PIXELS): torch's own convolution answers.
OFF_THE_BAND_PATH = {
    "inference": lambda conv: _no_grad(conv, _channels_last((1, 4, 80, 80))),
    "not channels-last": lambda conv: conv(torch.randn(1, 4, 80, 80)),
    "autocast bf16": lambda conv: _autocast(conv, _channels_last((1, 4, 80, 80))),
    "fp64": lambda conv: conv.double()(_channels_last((1, 4, 80, 80), dtype=torch.float64)),
    "frozen weight": lambda conv: conv.requires_grad_(False)(_channels_last((1, 4, 80, 80), requires_grad=True)),
    "below MIN_PIXELS": lambda conv: conv(_channels_last((1, 4, 16, 16))),
    # a device other than the CPU (meta: shapes only, no kernels; the band product is CPU code)
    "off the CPU": lambda conv: conv.to("meta")(_channels_last((1, 4, 80, 80), device="meta")),
}


def _no_grad(conv, inputs):
    with torch.no_grad():
        return conv(inputs)


def _autocast(conv, inputs):
    with torch.autocast("cpu", dtype=torch.bfloat16):
        return conv(inputs)


def test_the_band_path_is_taken_in_the_cpu_fp32_training_case():
    conv = nn.Conv2d(4, 4, 3, padding=1)
    use_band_gradients(conv)
    assert type(conv) is BandGradientConv2d
    assert conv(_channels_last((1, 4, 80, 80))).grad_fn.name() == "_BandConvolutionBackward"


@pytest.mark.parametrize("case", OFF_THE_BAND_PATH)
def test_torch_path_off_the_cpu_fp32_training_case(case, monkeypatch):
    taken, band = [], conv_backward._BandConvolution.apply
    monkeypatch.setattr(conv_backward._BandConvolution, "apply", lambda *args: taken.append(1) or band(*args))
    conv = nn.Conv2d(4, 4, 3, padding=1)
    use_band_gradients(conv)
    out = OFF_THE_BAND_PATH[case](conv)
    assert not taken, case  # inference included, where no grad_fn would tell
    assert out.grad_fn is None or out.grad_fn.name() != "_BandConvolutionBackward", case


@pytest.mark.parametrize("conv,expected", [
    (nn.Conv2d(4, 4, 3, padding=1), True),
    (nn.Conv2d(4, 4, 3, padding=2, dilation=2), True),
    (nn.Conv2d(4, 4, 3, padding=1, stride=2), False),
    (nn.Conv2d(4, 4, 3, padding=1, groups=2), False),
    (nn.Conv2d(4, 4, (3, 5), padding=(1, 2)), False),
    (nn.Conv2d(4, 4, 4, padding=2), False),
    (nn.Conv2d(4, 4, 3, padding=0), False),
    (nn.Conv2d(4, 4, 3, padding=1, padding_mode="reflect"), False),
    (nn.Conv2d(4, 4, 3, padding=(2, 1), dilation=(2, 1)), False),
])
def test_eligible_refuses_what_the_band_product_does_not_compute(conv, expected):
    assert eligible(conv) is expected
    assert use_band_gradients(conv) == int(expected)


def test_the_band_path_runs_only_where_it_was_measured_to_pay(monkeypatch):
    """One torch thread on an AVX2 CPU: band products; two threads, or a CPU kind not measured:
    torch's own backward."""
    threads = torch.get_num_threads()
    try:
        for capability, count, expected in (("AVX2", 1, True), ("AVX2", 2, False), ("AVX512", 1, False),
                                            ("DEFAULT", 1, False)):
            monkeypatch.setattr(torch.backends.cpu, "get_cpu_capability", lambda value=capability: value)
            torch.set_num_threads(count)
            assert MEASURED_RULE() is expected, (capability, count)
    finally:
        torch.set_num_threads(threads)
    monkeypatch.setattr(conv_backward, "pays", MEASURED_RULE)
    monkeypatch.setattr(torch.backends.cpu, "get_cpu_capability", lambda: "AVX512")
    conv = nn.Conv2d(4, 4, 3, padding=1)
    use_band_gradients(conv)
    assert conv(torch.randn(1, 4, 80, 80).contiguous(memory_format=torch.channels_last)).grad_fn.name() != \
        "_BandConvolutionBackward"


def test_a_frozen_weight_takes_torchs_path_and_gets_no_gradient(band_pays):
    """A weight that does not require a gradient (a frozen layer): torch's convolution, the input's
    gradient as torch computes it, no weight gradient and no band product."""
    conv = nn.Conv2d(8, 8, 3, padding=1).to(memory_format=torch.channels_last)
    reference = copy.deepcopy(conv)
    use_band_gradients(conv)
    for network in (conv, reference):
        network.weight.requires_grad_(False)
    inputs = torch.randn(1, 8, 80, 80).contiguous(memory_format=torch.channels_last)
    grads = []
    for network in (conv, reference):
        leaf = inputs.clone().requires_grad_(True)
        network(leaf).square().sum().backward()
        grads.append(leaf.grad)
    torch.testing.assert_close(grads[0], grads[1])
    assert conv.weight.grad is None and conv.bias.grad is not None and not band_pays
