"""The protocol is given one way in each API; the old ways warn for one release and give the same numbers."""

import dataclasses
import inspect

import pytest
from helpers import deprecated as _deprecated
from helpers import quiet as _quiet

import olv2bench
from olv2bench import EvalConfig, Evaluator
from olv2bench.evaluator import _Options, pair_frames
from olv2bench.frames.dataset import ground_truth_from_dict, predictions_from_dict
from olv2bench.testing import synthetic


@pytest.fixture(scope="module")
def scene():
    gt, pred = synthetic.make_case(
        synthetic.SceneSpec(frames=3, segments=1, lanes=4, elements=2),
        synthetic.PredSpec(quality=0.6, confidence_decimals=2, seed=5),
        seed=5,
    )
    return ground_truth_from_dict(gt), predictions_from_dict(pred)


def _fed(scene, ev):
    for g, p in pair_frames(*scene):
        ev.update(g.token, g, p)
    return ev


def _same(a, b):
    assert a.to_dict() == b.to_dict()


def test_evaluate_takes_protocol_and_the_config_way_warns(scene):
    gt, pred = scene
    documented = _quiet(lambda: olv2bench.evaluate(gt, pred, protocol="v1.0"))
    old = _deprecated(lambda: olv2bench.evaluate(gt, pred, config=EvalConfig(protocol="v1.0")), "protocol='v1.0'")
    _same(documented, old)
    assert documented.protocol == "v1.0"
    # A config that names the default, or the same protocol as the argument, is no old way.
    _same(_quiet(lambda: olv2bench.evaluate(gt, pred, config=EvalConfig())), olv2bench.evaluate(gt, pred))
    _same(_quiet(lambda: olv2bench.evaluate(gt, pred, "v1.0", config=EvalConfig(protocol="v1.0"))), documented)


def test_evaluate_protocols_takes_protocols(scene):
    gt, pred = scene
    both = _quiet(lambda: olv2bench.evaluate_protocols(gt, pred, ("v1.0", "v1.1"), config=EvalConfig(protocol="v1.0")))
    _same(both["v1.1"], olv2bench.evaluate(gt, pred, "v1.1"))  # config.protocol is not read
    _same(_quiet(lambda: olv2bench.evaluate_protocols(gt, pred, "v1.0"))["v1.0"], both["v1.0"])


def test_evaluator_takes_protocols_and_the_old_ways_warn(scene):
    one = _fed(scene, _quiet(lambda: Evaluator(protocols="v1.0")))
    _same(_fed(scene, _deprecated(lambda: Evaluator(protocol="v1.0"), "protocols='v1.0'")).compute(), one.compute())
    _same(_fed(scene, _deprecated(lambda: Evaluator("v1.0"), "protocols='v1.0'")).compute(), one.compute())
    old = _deprecated(lambda: Evaluator(config=EvalConfig(protocol="v1.0")), "protocols='v1.0'")
    _same(_fed(scene, old).compute(), one.compute())
    # A config of the default protocol with protocols= is not an old way (it was refused before).
    plain = _quiet(lambda: Evaluator(config=EvalConfig(f_score=False), protocols="v1.0"))
    assert plain.protocols == (olv2bench.Protocol.V1_0,) and plain.config.protocol is olv2bench.Protocol.V1_0


def test_evaluator_compute_protocol_warns_and_compute_all_does_not(scene):
    both = _fed(scene, Evaluator(protocols=("v1.0", "v1.1")))
    every = _quiet(both.compute_all)
    _same(_deprecated(lambda: both.compute(protocol="v1.1"), "compute_all()[protocol]"), every["v1.1"])
    _same(_quiet(both.compute), every["v1.0"])  # the first protocol


@pytest.mark.parametrize("build", ["protocol", "config"])
def test_an_old_way_that_chose_computes_protocol_keeps_it(scene, build):
    # Before, protocol= (or config.protocol) chose compute()'s protocol among protocols=; it still does, warned.
    if build == "protocol":
        ev = _deprecated(lambda: Evaluator(protocol="v1.1", protocols=("v1.0", "v1.1")), "first in protocols=")
    else:
        ev = _deprecated(lambda: Evaluator(config=EvalConfig(protocol="v1.1", f_score=False),
                                           protocols=("v1.0", "v1.1")), "first in protocols=")
    _fed(scene, ev)
    assert ev.compute().protocol == "v1.1"
    revived = _quiet(lambda: Evaluator.from_bytes(ev.to_bytes()))  # a saved state goes through no old way
    _same(revived.compute(), ev.compute())


def test_evaluate_and_evaluate_protocols_share_their_options_and_their_text():
    fields = {f.name: f.default for f in dataclasses.fields(_Options)}
    for func in (olv2bench.evaluate, olv2bench.evaluate_protocols):
        params = inspect.signature(func).parameters
        keyword = {n: p.default for n, p in params.items() if p.kind is inspect.Parameter.KEYWORD_ONLY}
        assert {n: v for n, v in keyword.items() if n not in ("config", "tie_order")} == fields
        assert list(keyword)[:2] == ["config", "tie_order"]
        for name in ["ground_truth", "predictions", *keyword]:
            assert f"\n    {name} :" in func.__doc__, (func.__name__, name)
        assert "{options}" not in func.__doc__ and "{inputs}" not in func.__doc__
