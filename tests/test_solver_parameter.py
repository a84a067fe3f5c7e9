"""SolverParameter from prototxt: Caffe's fields and defaults, its upgrades (solver_type, snapshot_prefix), its
CHECKs as located errors, the nets it names (train / test, NetState), and the device choice."""
from __future__ import annotations

import logging

import pytest
import torch

from msfnet_caffe.runtime.device import DeviceError
from msfnet_caffe.proto.caffe import Phase
from msfnet_caffe.proto import SchemaError
from msfnet_caffe.solver import (
    LrPolicy,
    Regularization,
    Solver,
    SolverError,
    read_solver_parameter,
    select_device,
)

pytestmark = pytest.mark.usefixtures("one_thread")

NET = """name: "tiny"
layer { name: "data" type: "DummyData" top: "data"
        dummy_data_param { shape { dim: 2 dim: 1 dim: 4 dim: 4 } data_filler { type: "gaussian" } } }
layer { name: "conv" type: "Convolution" bottom: "data" top: "conv"
        convolution_param { num_output: 1 kernel_size: 1 weight_filler { type: "gaussian" } } }
layer { name: "drop" type: "Dropout" bottom: "conv" top: "conv" include { stage: "noisy" } }
layer { name: "loss" type: "EuclideanLoss" bottom: "conv" bottom: "data" top: "loss" }
"""
BASE = 'base_lr: 0.1\nlr_policy: "fixed"\n'


def spec_of(text: str, name: str = "solver.prototxt", folder=None):
    if folder is None:
        return read_solver_parameter(text)
    path = folder / name
    path.write_text(text)
    return read_solver_parameter(path)


def test_defaults_are_caffe_proto_s():
    spec = spec_of('net: "n.prototxt"\n' + BASE)
    p = spec.params
    assert spec.type_name == "SGD" and spec.lr_policy is LrPolicy.FIXED
    assert spec.regularization is Regularization.L2
    assert (p.iter_size, p.average_loss, p.clip_gradients, p.random_seed, p.test_initialization) == (1, 1, -1, -1,
                                                                                                     True)
    assert (p.momentum2, p.delta, p.rms_decay) == (pytest.approx(0.999), pytest.approx(1e-8), pytest.approx(0.99))
    assert p.snapshot_after_train and p.max_iter == 0 and spec.test_nets == ()
    assert spec.train_net.path == "n.prototxt" and spec.train_net.phase is Phase.TRAIN


@pytest.mark.parametrize("text, where, message", [
    ('net: "n"\nbase_lr: 0.1\nlr_policy: "fixed"\nlearning_rate: 1\n', "4:1", "SolverParameter has no field "
                                                                            "'learning_rate'"),
    ('net: "n"\n' + BASE + 'type: "Adam"\nsolver_type: ADAM\n', "5:1", "solver_type field (enum) and the new type"),
    ('net: "n"\ntrain_net: "m"\n' + BASE, "2:1", "must not contain more than one of these fields"),
    (BASE, "1:1", "must specify a train net"),
    ('net: "n"\nbase_lr: 0.1\n', "1:1", "has no lr_policy"),
    ('net: "n"\nbase_lr: 0.1\nlr_policy: "cosine"\n', "3:1", "unknown lr_policy \"cosine\""),
    ('net: "n"\nlr_policy: "step"\ngamma: 0.5\n', "1:1", "needs stepsize > 0"),
    ('net: "n"\nlr_policy: "step"\nstepsize: 10\ngamma: -0.5\n', "4:1", "needs gamma >= 0"),
    ('net: "n"\nlr_policy: "poly"\npower: 2\n', "1:1", "divides by max_iter"),
    ('net: "n"\nlr_policy: "multistep"\nstepvalue: 20\nstepvalue: 10\n', "3:1", "stepvalue must increase"),
    ('net: "n"\n' + BASE + 'type: "LBFGS"\n', "4:1", "unknown solver type \"LBFGS\" (known: SGD, Nesterov"),
    ('net: "n"\n' + BASE + 'regularization_type: "L3"\n', "4:1", "unknown regularization_type \"L3\""),
    ('net: "n"\n' + BASE + 'snapshot_format: HDF5\n', "4:1", "HDF5 is not supported"),
    ('net: "n"\n' + BASE + 'debug_info: true\n', "4:1", "debug_info: true is not supported"),
    ('net: "n"\n' + BASE + 'iter_size: 0\n', "4:1", "iter_size must be >= 1"),
    ('net: "n"\n' + BASE + 'average_loss: 0\n', "4:1", "average_loss must be >= 1"),
    ('net: "n"\n' + BASE + 'max_iter: -5\n', "4:1", "max_iter must be >= 0"),
    ('net: "n"\n' + BASE + 'base_lr: 0.2\n', "4:1", "is given again"),
    ('net: "n"\n' + BASE + 'test_net: "t1"\ntest_net: "t2"\ntest_iter: 5\n', "6:1", "test_iter must be specified "
                                                                                  "for each test network"),
    ('train_net: "n"\n' + BASE + 'test_iter: 5\ntest_interval: 10\n', "4:1", "test_iter must be specified"),
    ('net: "n"\n' + BASE + 'test_iter: 5\n', "1:1", "need test_interval > 0"),
    ('net: "n"\n' + BASE + 'test_iter: 5\ntest_iter: 5\ntest_interval: 9\ntest_state { stage: "a" }\n', "7:1",
     "test_state must be unspecified or specified once per test net"),
    ('net: "n"\n' + BASE + 'type: "AdaGrad"\nmomentum: 0.9\n', "5:1", "Momentum cannot be used with AdaGrad"),
])
def test_bad_solvers_fail_at_the_field(text, where, message):
    with pytest.raises(SchemaError) as error:
        spec_of(text)
    assert str(error.value).startswith(f"<string>:{where}: "), str(error.value)
    assert message in str(error.value)


def test_errors_name_the_solver_file(tmp_path):
    with pytest.raises(SchemaError, match=r"solver\.prototxt:3:1: unknown lr_policy"):
        spec_of('net: "n"\nbase_lr: 1\nlr_policy: "sometimes"\n', folder=tmp_path)
    with pytest.raises(FileNotFoundError, match="nowhere.prototxt"):
        read_solver_parameter("nowhere.prototxt")


def test_the_deprecated_solver_type_enum_is_upgraded():
    assert spec_of('net: "n"\n' + BASE + "solver_type: ADAM\n").type_name == "Adam"
    assert spec_of('net: "n"\n' + BASE + "solver_type: 3\n").type_name == "RMSProp"


def test_snapshot_prefix_upgrade(tmp_path, caplog):
    with caplog.at_level(logging.INFO, logger="msfnet_caffe"):
        assert spec_of('net: "n"\n' + BASE, folder=tmp_path).snapshot_prefix == str(tmp_path / "solver")
    assert f"snapshot_prefix was not specified and is set to {tmp_path / 'solver'}" in caplog.messages
    (tmp_path / "snaps").mkdir()
    spec = spec_of(f'net: "n"\n{BASE}snapshot_prefix: "{tmp_path / "snaps"}"\n', "run.prototxt", tmp_path)
    assert spec.snapshot_prefix == str(tmp_path / "snaps" / "run")
    spec = spec_of(f'net: "n"\n{BASE}snapshot_prefix: "{tmp_path / "snaps" / "x"}"\n', folder=tmp_path)
    assert spec.snapshot_prefix == str(tmp_path / "snaps" / "x")


def test_ignored_fields_are_warned_about(caplog):
    with caplog.at_level(logging.WARNING, logger="msfnet_caffe"):
        spec_of('net: "n"\nbase_lr: 0.1\nlr_policy: "fixed"\ngamma: 0.1\nstepsize: 5\nmomentum2: 0.9\n')
    assert caplog.messages == ['<string>:4:1: gamma is not used by lr_policy "fixed" (ignored)',
                               '<string>:5:1: stepsize is not used by lr_policy "fixed" (ignored)',
                               "<string>:6:1: momentum2 is not used by solver type SGD (ignored)"]


def test_test_nets_in_caffe_s_order():
    spec = spec_of('net: "n"\ntest_net: "t"\ntest_iter: 3\ntest_iter: 4\ntest_iter: 5\ntest_interval: 10\n'
                   f"test_net_param {{ {NET} }}\n" + BASE)
    assert [s.description for s in spec.test_nets] == ["test_net_param", "test_net file: t", "net file: n"]
    assert all(s.phase is Phase.TEST for s in spec.test_nets)
    assert spec.test_nets[0].load()["name"] == "tiny"


def test_missing_net_file_is_reported_at_the_field_when_the_solver_builds(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    spec = spec_of('net: "missing.prototxt"\n' + BASE)  # reading the parameters does not open the net
    with pytest.raises(SchemaError, match=r"<string>:1:1: net file 'missing.prototxt' does not exist \(net paths "
                                          r"are resolved against the current directory"):
        Solver(spec)


def test_net_state_merges_the_net_s_state_and_train_state(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "net.prototxt").write_text('state { level: 2 }\n' + NET)
    solver = Solver('net: "net.prototxt"\n' + BASE + 'train_state { stage: "noisy" }\nsnapshot_after_train: false\n'
                    'test_iter: 1\ntest_interval: 5\n')
    assert "drop" in solver.net.layer_names and solver.net.level == 2 and solver.net.stages == {"noisy"}
    assert solver.net.phase is Phase.TRAIN
    test_net = solver.test_nets[0]
    assert "drop" not in test_net.layer_names and test_net.phase is Phase.TEST
    assert test_net.layer("conv").blobs[0] is solver.net.layer("conv").blobs[0]  # ShareTrainedLayersWith


def test_snapshot_prefix_must_be_writable(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "net.prototxt").write_text(NET)
    with pytest.raises(SchemaError, match=r"<string>:4:1: Cannot write to snapshot prefix 'no/such/dir/x'"):
        Solver('net: "net.prototxt"\n' + BASE + 'snapshot_prefix: "no/such/dir/x"\n')


def test_a_net_with_input_layers_needs_a_feed(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "net.prototxt").write_text(NET.replace('type: "DummyData"', 'type: "Input"').replace(
        "dummy_data_param { shape { dim: 2 dim: 1 dim: 4 dim: 4 } data_filler { type: \"gaussian\" } }",
        "input_param { shape { dim: 2 dim: 1 dim: 4 dim: 4 } }"))
    with pytest.raises(SolverError, match=r"net 'tiny' \(TRAIN\) has blobs fed from outside \(data: Input layers"):
        Solver('net: "net.prototxt"\n' + BASE + "snapshot_after_train: false\n")


class TestDevice:
    @pytest.fixture
    def no_cuda(self, monkeypatch):
        monkeypatch.setattr(torch.cuda, "is_available", lambda: False)

    @pytest.fixture
    def one_gpu(self, monkeypatch):
        monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
        monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)

    def test_cpu_unless_asked(self, no_cuda):
        assert select_device(None, spec_of('net: "n"\n' + BASE)) == torch.device("cpu")  # default GPU is unset
        assert select_device(None, spec_of('net: "n"\n' + BASE + "solver_mode: CPU\n")).type == "cpu"
        assert select_device("cpu") == torch.device("cpu")

    @pytest.mark.parametrize("gpu, message", [("0", r"--gpu 0 asks for CUDA, but CUDA is not available"),
                                              ("all", r"--gpu all asks for CUDA"),
                                              (None, r"<string>:4:1: solver_mode: GPU \(device_id 1\) asks for CUDA")])
    def test_cuda_without_cuda_is_an_error(self, no_cuda, gpu, message):
        spec = spec_of('net: "n"\n' + BASE + "solver_mode: GPU\ndevice_id: 1\n")
        with pytest.raises(DeviceError, match=message):
            select_device(gpu, spec)

    def test_device_ids(self, one_gpu):
        assert select_device("0") == torch.device("cuda", 0)
        assert select_device("all") == torch.device("cuda", 0)
        assert select_device(None, spec_of('net: "n"\n' + BASE + "solver_mode: GPU\n")) == torch.device("cuda", 0)
        with pytest.raises(DeviceError, match="there is no CUDA device 3"):
            select_device("3")
        with pytest.raises(DeviceError, match="training on 2 GPUs .* is not implemented"):
            select_device("0,1")
        with pytest.raises(DeviceError, match="expected 'cpu', 'all' or device ids"):
            select_device("gpu0")
