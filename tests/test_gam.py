"""GAMLayer: eq. 5-8 against a hand-assembled computation, sequences, fusions, and a training run."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from torch import Tensor, nn

import gamdtp
from gamdtp.layers import GAMLayer, radius_graph, sequences_from_ids

D = 16
MAMBA = {"d_state": 8, "head_dim": 8, "chunk_size": 4}


def _layer(**kwargs) -> GAMLayer:
    layer = GAMLayer(D, num_heads=4, dropout=0.0, mamba_kwargs=MAMBA, **kwargs).double().eval()
    for parameter in layer.parameters():  # move LayerNorm/bias parameters off their (1, 0) init
        parameter.data.add_(0.1 * torch.randn_like(parameter))
    return layer


def _graph(num_nodes: int, num_edges: int, num_src: int | None = None) -> tuple[Tensor, Tensor]:
    src = torch.randint(0, num_nodes if num_src is None else num_src, (num_edges,))
    dst = torch.randint(0, num_nodes, (num_edges,))
    return torch.stack([src, dst]), torch.randn(num_edges, D, dtype=torch.float64)


def _mamba_by_hand(layer: GAMLayer, h: Tensor, sequences: list[list[int]]) -> Tensor:
    """Mamba2 run separately on every sequence (valid entries in order) and on every other node."""
    out = torch.zeros_like(h)
    covered = set()
    for row in sequences:
        nodes = [n for n in row if n >= 0]
        if nodes:
            out[nodes] = layer.mamba(h[nodes].unsqueeze(0))[0]
            covered.update(nodes)
    for n in range(h.size(0)):
        if n not in covered:
            out[n] = layer.mamba(h[n].view(1, 1, -1))[0, 0]
    return out


def _by_hand(
    layer: GAMLayer,
    x: Tensor,
    edge_index: Tensor,
    edge_attr: Tensor,
    sequences: list[list[int]],
    x_src: Tensor | None = None,
) -> Tensor:
    """Eq. 5-8 (and the fusion table) assembled from the sub-modules."""
    ln = layer.norm
    h = F.layer_norm(x, (D,), ln.weight, ln.bias, ln.eps)
    a = m = None
    if layer.attention is not None:
        src = h if x_src is None else F.layer_norm(x_src, (D,), layer.norm_src.weight, layer.norm_src.bias)
        e = F.layer_norm(edge_attr, (D,), layer.norm_edge.weight, layer.norm_edge.bias)
        a = layer.attention((src, h), edge_index, e)
    if layer.mamba is not None:
        m = _mamba_by_hand(layer, h, sequences)
    p_a = None if a is None else x + a  # eq. 6
    p_m = None if m is None else x + m  # eq. 5
    paper = layer.residual == "paper"
    if layer.fusion == "attention":
        out = p_a
    elif layer.fusion == "mamba":
        out = p_m
    elif layer.fusion == "sum":
        out = p_a + p_m if paper else x + a + m
    else:
        g = torch.sigmoid((p_m + p_a) @ layer.gate.weight.T + layer.gate.bias)  # eq. 7
        out = x + g * p_a + (1 - g) * p_m if paper else x + g * a + (1 - g) * m  # eq. 8
    if layer.ffn is not None:
        z = F.layer_norm(out, (D,), layer.norm_ffn.weight, layer.norm_ffn.bias)
        lin1, lin2 = layer.ffn.net[0], layer.ffn.net[3]
        out = out + torch.relu(z @ lin1.weight.T + lin1.bias) @ lin2.weight.T + lin2.bias
    return out


SEQUENCES = [[0, 3, -1, 5], [-1, 1, 2, -1], [7, -1, -1, -1]]  # nodes 4, 6, 8 in no sequence


@pytest.mark.parametrize("fusion", ["gate", "sum", "attention", "mamba"])
@pytest.mark.parametrize("residual", ["paper", "single"])
@pytest.mark.parametrize("ffn", [True, False])
def test_matches_hand_assembled_equations(fusion: str, residual: str, ffn: bool) -> None:
    layer = _layer(fusion=fusion, residual=residual, ffn=ffn)
    x = torch.randn(9, D, dtype=torch.float64)
    edge_index, edge_attr = _graph(9, 30)
    out = layer(x, edge_index, torch.tensor(SEQUENCES), edge_attr)
    expected = _by_hand(layer, x, edge_index, edge_attr, SEQUENCES)
    torch.testing.assert_close(out, expected, rtol=1e-9, atol=1e-9)


def test_paper_gate_is_literal_eq8() -> None:
    """residual="paper" keeps eq. 8's second P: out = 2P + G*A + (1-G)*M."""
    paper, single = _layer(ffn=False, residual="paper"), _layer(ffn=False, residual="single")
    single.load_state_dict(paper.state_dict())
    x = torch.randn(9, D, dtype=torch.float64)
    edge_index, edge_attr = _graph(9, 20)
    sequences = torch.tensor(SEQUENCES)
    difference = paper(x, edge_index, sequences, edge_attr) - single(x, edge_index, sequences, edge_attr)
    torch.testing.assert_close(difference, x)


def _mean_norms(residual: str | None, num_layers: int = 4) -> list[float]:
    """The mean node-feature norm before and after each of ``num_layers`` stacked fresh layers."""
    torch.manual_seed(0)
    options = {} if residual is None else {"residual": residual}
    layers = [GAMLayer(D, num_heads=4, mamba_kwargs=MAMBA, **options).eval() for _ in range(num_layers)]
    x = torch.randn(40, D)
    edge_index, edge_attr = _graph(40, 120)
    sequences = sequences_from_ids(torch.arange(40) // 8)
    norms = [x.norm(dim=-1).mean().item()]
    with torch.no_grad():
        for layer in layers:
            x = layer(x, edge_index, sequences, edge_attr.float())
            norms.append(x.norm(dim=-1).mean().item())
    return norms


def test_default_residual_keeps_the_scale_of_stacked_layers() -> None:
    """For reuse the default is one residual P: four stacked layers do not double the features each time."""
    assert GAMLayer(D, num_heads=4, mamba_kwargs=MAMBA).residual == "single"
    default, paper = _mean_norms(None), _mean_norms("paper")
    assert default == _mean_norms("single")
    assert default[-1] < 3 * default[0], default
    assert paper[-1] > 8 * paper[0], paper  # eq. 8 as written: about 2x per layer


def test_gamdtp_keeps_the_papers_residual_unless_its_config_says_otherwise() -> None:
    """The network passes GAMDTPConfig.gam_residual ("paper" by default) to every fused layer."""
    from gamdtp.network import GAMDTP, GAMDTPConfig

    assert GAMDTPConfig().gam_residual == "paper"
    tiny = {"hidden_dim": 8, "num_heads": 2, "num_rep": 1, "mamba_kwargs": {"d_state": 4, "head_dim": 4}}
    for expected, options in (("paper", {}), ("single", {"gam_residual": "single"})):
        layers = [m for m in GAMDTP(**tiny, **options).modules() if isinstance(m, GAMLayer)]
        fused = [m for m in layers if m.fusion in ("gate", "sum")]
        assert fused and all(m.residual == expected for m in fused)
        # the map encoder's layers are attention-only, where the residual form makes no difference
        assert all(m.fusion == "attention" for m in layers if m not in fused)


def test_bad_inputs_name_the_argument_and_the_expected_shape() -> None:
    torch.manual_seed(0)
    layer = GAMLayer(D, num_heads=4, mamba_kwargs=MAMBA)
    x, edge_index = torch.randn(6, D), torch.randint(0, 6, (2, 10))
    edge_attr = torch.randn(10, D)
    cases = [
        (
            (torch.randn(6, 8), edge_index, None, edge_attr),
            rf"x must have shape \[N, {D}\] \(hidden_dim={D}\), got \[6, 8\]",
        ),
        ((torch.randn(D), edge_index, None, edge_attr), rf"x must have shape \[N, {D}\].*got \[{D}\]"),
        (
            (x, edge_index, None, torch.randn(10, 8)),
            rf"edge_attr must have shape \[E, {D}\] \(edge_dim={D}\), got \[10, 8\]",
        ),
        ((x, edge_index, None, edge_attr[:9]), "edge_attr has 9 rows but edge_index has 10 edges"),
        (
            (x.double(), edge_index, None, edge_attr),
            "x is torch.float64 but the GAMLayer's parameters are torch.float32",
        ),
        ((x, edge_index, None, edge_attr.double()), "edge_attr is torch.float64 but .* torch.float32"),
        ((x, edge_index.float(), None, edge_attr), "edge_index must be int64"),
        ((x, edge_index, None, edge_attr, torch.randn(6, 8)), rf"x_src must have shape \[N_src, {D}\]"),
    ]
    for arguments, message in cases:
        with pytest.raises(ValueError, match=message):
            layer(*arguments)
    bipartite = GAMLayer(D, num_heads=4, bipartite=True, src_dim=8, mamba_kwargs=MAMBA)
    with pytest.raises(ValueError, match=r"x_src must have shape \[N_src, 8\] \(src_dim=8\), got \[5, 16\]"):
        bipartite(x, torch.randint(0, 5, (2, 10)), None, edge_attr, torch.randn(5, D))
    assert bipartite(x, torch.randint(0, 5, (2, 10)), None, edge_attr, torch.randn(5, 8)).shape == (6, D)
    assert layer.double()(x.double(), edge_index, None, edge_attr.double()).dtype == torch.float64


def test_bipartite_matches_hand_assembled() -> None:
    layer = _layer(bipartite=True)
    x, x_src = torch.randn(9, D, dtype=torch.float64), torch.randn(13, D, dtype=torch.float64)
    edge_index, edge_attr = _graph(9, 40, num_src=13)
    out = layer(x, edge_index, torch.tensor(SEQUENCES), edge_attr, x_src=x_src)
    torch.testing.assert_close(out, _by_hand(layer, x, edge_index, edge_attr, SEQUENCES, x_src), rtol=1e-9, atol=1e-9)
    assert out.shape == (9, D)


def test_padding_and_other_sequences_do_not_matter() -> None:
    layer = _layer(fusion="mamba")
    x = torch.randn(9, D, dtype=torch.float64)
    no_edges = torch.empty(2, 0, dtype=torch.long)
    compact = torch.tensor([[0, 3, 5], [1, 2, -1], [7, -1, -1]])
    padded = torch.tensor(
        [[-1, 1, -1, -1, 2, -1], [-1, -1, -1, -1, -1, -1], [7, -1, -1, -1, -1, -1], [0, -1, 3, 5, -1, -1]]
    )
    reference = layer(x, no_edges, compact)
    torch.testing.assert_close(layer(x, no_edges, padded), reference, rtol=1e-12, atol=1e-12)
    # nodes 0, 3, 5 do not see the nodes of the other sequences or the loose nodes
    changed = x.clone()
    changed[[1, 2, 4, 7, 8]] = torch.randn(5, D, dtype=torch.float64)
    out = layer(changed, no_edges, compact)
    torch.testing.assert_close(out[[0, 3, 5]], reference[[0, 3, 5]], rtol=1e-12, atol=1e-12)
    # a loose node equals its own length-1 sequence
    torch.testing.assert_close(reference[4:5], layer(x[4:5], no_edges, torch.tensor([[0]])), rtol=1e-12, atol=1e-12)


def test_mamba_branch_is_causal_along_the_order() -> None:
    layer = _layer(fusion="mamba")
    x = torch.randn(6, D, dtype=torch.float64)
    no_edges = torch.empty(2, 0, dtype=torch.long)
    order = torch.tensor([[4, 1, 5, 0, 3, 2]])  # scan order differs from node order
    reference = layer(x, no_edges, order)
    changed = x.clone()
    changed[0] += torch.randn(D, dtype=torch.float64)  # position 3 in the scan (not a constant: LN removes it)
    out = layer(changed, no_edges, order)
    torch.testing.assert_close(out[[4, 1, 5]], reference[[4, 1, 5]], rtol=0, atol=0)
    assert not torch.allclose(out[[3, 2]], reference[[3, 2]])


@pytest.mark.parametrize("fusion", ["gate", "mamba"])
def test_streaming_two_frames_equals_one_pass(fusion: str) -> None:
    """Frames 0-2, then frame 3 alone (with the caches and the earlier inputs as sources), equal one pass."""
    layer = _layer(fusion=fusion)
    num_agents, num_steps = 3, 4
    node = torch.arange(num_agents * num_steps).view(num_agents, num_steps)  # node = agent * T + t
    step = node % num_steps
    x = torch.randn(node.numel(), D, dtype=torch.float64)
    # causal edges: every node receives from all nodes of earlier or the same step (no self-loop)
    src, dst = torch.meshgrid(node.flatten(), node.flatten(), indexing="ij")
    keep = (step.flatten()[src] <= step.flatten()[dst]) & (src != dst)
    edge_index = torch.stack([src[keep], dst[keep]])  # [2, E]
    edge_attr = torch.randn(edge_index.size(1), D, dtype=torch.float64)
    full = layer(x, edge_index, node, edge_attr)

    old = node[:, :3].flatten()  # frames 0-2 as one call; new = frame 3
    in_old = step.flatten()[edge_index[1]] < 3
    remap = torch.full((node.numel(),), -1).index_copy(0, old, torch.arange(old.numel()))
    first, state = layer(
        x[old], remap[edge_index[:, in_old]], remap[node[:, :3]], edge_attr[in_old], return_mamba_state=True
    )
    torch.testing.assert_close(first, full[old], rtol=1e-10, atol=1e-10)
    new = node[:, 3]
    sources = torch.cat([old, new])  # cached inputs of earlier frames, then the new nodes
    source_position = torch.full((node.numel(),), -1).index_copy(0, sources, torch.arange(sources.numel()))
    target_position = torch.full((node.numel(),), -1).index_copy(0, new, torch.arange(new.numel()))
    into_new = ~in_old
    frame_edges = torch.stack([source_position[edge_index[0, into_new]], target_position[edge_index[1, into_new]]])
    second = layer(
        x[new],
        frame_edges,
        torch.arange(num_agents).unsqueeze(-1),
        edge_attr[into_new],
        x_src=x[sources],
        mamba_state=state,
    )
    torch.testing.assert_close(second, full[new], rtol=1e-10, atol=1e-10)


def test_no_sequences_and_no_edges() -> None:
    layer = _layer(ffn=False)
    x = torch.randn(5, D, dtype=torch.float64)
    no_edges = torch.empty(2, 0, dtype=torch.long)
    out = layer(x, no_edges, None, torch.empty(0, D, dtype=torch.float64))
    expected = _by_hand(layer, x, no_edges, torch.empty(0, D, dtype=torch.float64), [])
    torch.testing.assert_close(out, expected, rtol=1e-9, atol=1e-9)
    empty_sequences = torch.empty(0, 0, dtype=torch.long)
    torch.testing.assert_close(layer(x, no_edges, empty_sequences, torch.empty(0, D, dtype=torch.float64)), out)


def test_without_edge_features() -> None:
    layer = GAMLayer(D, num_heads=4, edge_dim=0, mamba_kwargs=MAMBA)
    assert layer.norm_edge is None and layer.attention.edge_dim is None
    edge_index = torch.tensor([[0, 1, 2], [1, 2, 0]])
    assert layer(torch.randn(3, D), edge_index).shape == (3, D)
    with pytest.raises(ValueError, match="edge_dim=0"):
        layer(torch.randn(3, D), edge_index, edge_attr=torch.randn(3, D))


def test_sequences_from_ids_matches_python_sort() -> None:
    seq_id = torch.tensor([5, -1, 2, 5, 2, 9, 5, -1, 2])
    position = torch.tensor([3.0, 0.0, 1.0, -1.0, 1.0, 7.0, 0.5, 2.0, 0.0])
    out = sequences_from_ids(seq_id, position)
    rows = []
    for sid in sorted(set(seq_id.tolist()) - {-1}):
        nodes = [n for n in range(9) if seq_id[n] == sid]
        rows.append(sorted(nodes, key=lambda n: (position[n].item(), n)))
    width = max(len(r) for r in rows)
    expected = torch.tensor([r + [-1] * (width - len(r)) for r in rows])
    assert torch.equal(out, expected)  # [[8, 2, 4], [3, 6, 0], [5, -1, -1]]: ties keep node order
    assert torch.equal(sequences_from_ids(torch.tensor([1, 0, 1])), torch.tensor([[1, -1], [0, 2]]))
    assert sequences_from_ids(-torch.ones(4, dtype=torch.long)).shape == (0, 0)
    with pytest.raises(ValueError, match="position"):
        sequences_from_ids(seq_id, position[:3])
    for ids in (torch.tensor([0.0, 0.0, 1.5]), torch.tensor([True, False])):
        with pytest.raises(ValueError, match=rf"seq_id must hold integer sequence ids .*got {ids.dtype}"):
            sequences_from_ids(ids)
    assert torch.equal(sequences_from_ids(torch.tensor([1, 0, 1], dtype=torch.int32)), torch.tensor([[1, -1], [0, 2]]))


def test_bad_arguments() -> None:
    with pytest.raises(ValueError, match="fusion"):
        GAMLayer(D, fusion="concat", mamba_kwargs=MAMBA)
    with pytest.raises(ValueError, match="residual"):
        GAMLayer(D, residual="double", mamba_kwargs=MAMBA)
    with pytest.raises(ValueError, match="x_src"):
        GAMLayer(D, fusion="mamba", bipartite=True, mamba_kwargs=MAMBA)
    layer = GAMLayer(D, num_heads=4, mamba_kwargs=MAMBA)
    x, edge_index = torch.randn(4, D), torch.tensor([[0], [1]])
    edge_attr = torch.randn(1, D)
    with pytest.raises(ValueError, match="mamba_state"):
        layer(x, edge_index, None, edge_attr, return_mamba_state=True)
    with pytest.raises(ValueError, match="mamba_state"):
        GAMLayer(D, 4, fusion="attention")(x, edge_index, torch.tensor([[0, 1]]), edge_attr, return_mamba_state=True)
    with pytest.raises(ValueError, match="more than once"):
        layer(x, edge_index, torch.tensor([[0, 1], [1, -1]]), edge_attr)
    with pytest.raises(ValueError, match="outside"):
        layer(x, edge_index, torch.tensor([[0, 4]]), edge_attr)
    with pytest.raises(ValueError, match="int64"):
        layer(x, edge_index, torch.tensor([[0.0, 1.0]]), edge_attr)
    with pytest.raises(ValueError, match="edge_attr"):
        layer(x, edge_index)
    with pytest.raises(ValueError, match="x_src"):
        GAMLayer(D, num_heads=4, bipartite=True, mamba_kwargs=MAMBA)(x, edge_index, edge_attr=edge_attr)


def test_only_needed_branches_are_built_and_all_parameters_train() -> None:
    assert GAMLayer(D, 4, fusion="attention", mamba_kwargs=MAMBA).mamba is None
    assert GAMLayer(D, 4, fusion="mamba", mamba_kwargs=MAMBA).attention is None
    layer = GAMLayer(D, 4, bipartite=True, mamba_kwargs=MAMBA)
    edge_index, edge_attr = _graph(6, 20, num_src=5)
    out = layer(torch.randn(6, D), edge_index, torch.tensor([[0, 2, 4]]), edge_attr.float(), x_src=torch.randn(5, D))
    out.square().sum().backward()
    missing = [name for name, p in layer.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0]
    assert not missing


def test_top_level_import() -> None:
    assert gamdtp.GAMLayer is GAMLayer


class _TwoLayerGAM(nn.Module):
    """A small PyG-style model: input MLP, two GAMLayers on a radius graph, a linear read-out."""

    def __init__(self) -> None:
        super().__init__()
        self.embed = nn.Linear(3, D)
        self.edge_embed = nn.Linear(3, D)
        self.layers = nn.ModuleList(GAMLayer(D, num_heads=4, dropout=0.0, mamba_kwargs=MAMBA) for _ in range(2))
        self.head = nn.Linear(D, 1)

    def forward(self, features: Tensor, pos: Tensor, edge_index: Tensor, sequences: Tensor) -> Tensor:
        relative = pos[edge_index[0]] - pos[edge_index[1]]  # [E, 2]
        edge_attr = self.edge_embed(torch.cat([relative, relative.norm(dim=-1, keepdim=True)], dim=-1))
        x = self.embed(features)  # [N, D]
        for layer in self.layers:
            x = layer(x, edge_index, sequences, edge_attr)
        return self.head(x).squeeze(-1)  # [N]


@pytest.mark.slow
def test_two_layer_model_trains_on_a_toy_target() -> None:
    batch = torch.arange(3).repeat_interleave(20)  # three random graphs of 20 nodes
    pos = torch.rand(60, 2)
    features = torch.randn(60, 3)
    edge_index = radius_graph(pos, 0.4, batch)  # [2, E]
    sequences = sequences_from_ids(batch, pos[:, 0])  # per graph, nodes ordered along x
    # target: the mean first feature of the neighbours plus the running mean along the sequence
    degree = torch.bincount(edge_index[1], minlength=60).clamp(min=1)
    neighbour_mean = torch.zeros(60).index_add_(0, edge_index[1], features[edge_index[0], 0]) / degree
    running = torch.zeros(60)
    for row in sequences:
        values = features[row, 1]
        running[row] = values.cumsum(0) / torch.arange(1, row.numel() + 1)
    target = neighbour_mean + running

    model = _TwoLayerGAM()
    optimiser = torch.optim.Adam(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(60):
        optimiser.zero_grad()
        loss = F.mse_loss(model(features, pos, edge_index, sequences), target)
        loss.backward()
        optimiser.step()
        losses.append(loss.item())
    assert losses[-1] < 0.3 * losses[0], losses[::10]


def test_bf16_autocast_stays_close_and_trains() -> None:
    layer = GAMLayer(D, num_heads=4, mamba_kwargs=MAMBA).eval()
    x = torch.randn(30, D)
    edge_index, edge_attr = _graph(30, 90)
    sequences = sequences_from_ids(torch.arange(30) % 4)
    reference = layer(x, edge_index, sequences, edge_attr.float())
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = layer(x, edge_index, sequences, edge_attr.float())
    assert (out.float() - reference).abs().max() < 2e-2 * reference.abs().max()
    out.float().square().mean().backward()
    assert all(torch.isfinite(p.grad).all() for p in layer.parameters() if p.grad is not None)
