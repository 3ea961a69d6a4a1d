import torch
import torch.nn.functional as F

from torchrl_vdrl.activations import Mish, mish, mish_and_derivative


def test_values_match_f_mish_over_a_wide_range():
    x = torch.linspace(-60, 60, 10001)
    torch.testing.assert_close(mish(x), F.mish(x), rtol=1e-6, atol=1e-6)
    assert torch.isfinite(mish(torch.tensor([1e4, -1e4]))).all()


def test_gradients_match_f_mish():
    x = torch.randn(4, 64, 32) * 5
    a, b = x.clone().requires_grad_(), x.clone().requires_grad_()
    g = torch.randn_like(x)
    (mish(a) * g).sum().backward()
    (F.mish(b) * g).sum().backward()
    torch.testing.assert_close(a.grad, b.grad, rtol=1e-5, atol=1e-6)


def test_gradcheck_in_double():
    x = (torch.randn(50, dtype=torch.double) * 6).requires_grad_()
    assert torch.autograd.gradcheck(Mish(), (x,))


def test_under_vmap_falls_back_to_reference():
    x = torch.randn(3, 7)
    torch.testing.assert_close(torch.vmap(mish)(x), F.mish(x))


def test_forward_only_kernel_equals_the_differentiable_one_bitwise():
    """Without a gradient mish runs a value-only kernel (the target's chain); it must not change a single bit, or the
    online and target critics of equal weights would sample different returns from the same noise."""
    x = torch.randn(1000) * 8
    with_graph = mish(x.clone().requires_grad_()).detach()
    assert torch.equal(mish(x), with_graph)


def test_value_and_derivative_match_autograd_of_f_mish():
    x = (torch.randn(3, 500) * 6).requires_grad_()
    value, derivative = mish_and_derivative(x)
    assert not value.requires_grad and not derivative.requires_grad
    reference = F.mish(x)
    (grad,) = torch.autograd.grad(reference.sum(), x)
    torch.testing.assert_close(value, reference.detach(), rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(derivative, grad, rtol=1e-5, atol=1e-6)


def test_inside_torch_compile_mish_is_the_one_exponential_formula_with_f_mishs_values_and_gradients():
    """A compiled update fuses the formula's plain ops into its own kernels (``F.mish``'s lowering, three
    transcendentals, made a compiled VDRL update 2x slower on a CPU): the traced graph holds one exponential and no
    ``F.mish``, and gives ``F.mish``'s values and gradients, past the clamp at x = 20 too."""
    called = []

    def backend(graph_module, example_inputs):
        called.extend(node.target for node in graph_module.graph.nodes if node.op == "call_function")
        return graph_module.forward

    x = torch.linspace(-30, 30, 601)
    a, b = x.clone().requires_grad_(), x.clone().requires_grad_()
    y = torch.compile(Mish(), backend=backend, fullgraph=True)(a)
    assert F.mish not in called and called.count(torch.exp) == 1, called
    torch.testing.assert_close(y, F.mish(b), rtol=1e-6, atol=1e-6)
    g = torch.randn_like(x)
    (y * g).sum().backward()
    (F.mish(b) * g).sum().backward()
    torch.testing.assert_close(a.grad, b.grad, rtol=1e-5, atol=1e-6)
