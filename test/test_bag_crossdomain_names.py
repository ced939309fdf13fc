"""
A bag whose task descriptions carry feature names, learned offline with the correspondence prior.

The multi-group sample bag (``bag generate --feature-names``) names each group's
Objectworld features: the names survive the bag (CDR, schema), learning the bag offline
equals the engine fed the same named descriptions directly, and a copy with the names
stripped is learned as unnamed groups.
"""

import dataclasses
from pathlib import Path

import numpy as np

from elirl_ros.bag import cdr
from elirl_ros.bag.mcap_io import BagReader, BagWriter
from elirl_ros.convert import demo_from_msg, task_spec_from_msg
from elirl_ros.core.crossdomain import correspondence_map
from elirl_ros.engine import EngineConfig, LearnerEngine
from elirl_ros.domains.objectworld import objectworld_feature_names
from elirl_ros.experiments.crossdomain import shared_vocabulary
from elirl_ros.offline.learn import learn_from_bag

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / 'bags' / 'crossdomain_sample.mcap'
TASK = 'elirl_msgs/msg/TaskDescription'
#: the sample's groups: small Objectworld 8x8 (3 outer, 2 inner colours: d = 36) and
#: Objectworld 8x8 (5 outer, 2 inner: d = 50)
NAMES = {'small': objectworld_feature_names(8, 3, 2), 'ow8': objectworld_feature_names(8, 5, 2)}
VOCAB = shared_vocabulary(list(NAMES.values()))


def _config():
    return EngineConfig(cross_domain=True, psi_prior='correspondence', k=3, mu=0.1,
                        psi_ridge=0.1, feature_vocabulary=' '.join(VOCAB),
                        latent_dim=len(VOCAB), hessian='covariance')


def _unnamed_bag(tmp_path):
    out = tmp_path / 'unnamed.mcap'
    with BagReader(SAMPLE) as r, BagWriter(out) as w:
        for name, info in r.topics.items():
            w.add_topic(name, info.type_name, info.qos)
        for m in r.messages():
            data = m.data
            if m.type_name == TASK:
                msg = cdr.deserialize(data, TASK)
                assert list(msg.feature_names) == NAMES[msg.group_id]   # the sample is named
                assert len(NAMES[msg.group_id]) == msg.feature_dim
                msg.feature_names = []
                data = cdr.serialize(msg, TASK)
            w.write(m.topic, data, m.log_time_ns)
    return out


def test_the_sample_names_its_features_and_learning_it_equals_the_engine():
    bag = SAMPLE
    with BagReader(bag) as r:
        assert 'string[] feature_names' in r.topics['/tasks'].schema_text
        msgs = [(m.type_name, cdr.deserialize(m.data, m.type_name)) for m in r.messages()]
    specs = [task_spec_from_msg(m) for t, m in msgs if t == TASK]
    assert len(specs) == 8
    for s in specs:
        assert s.feature_names == tuple(NAMES[s.group_id])
    engine, counts = learn_from_bag(str(bag), _config())
    assert counts['tasks'] == 8 and counts['demos'] == 32
    assert engine.stats()['rejected_total'] == 0
    direct = LearnerEngine(_config())
    for t, m in msgs:
        if t == TASK:
            direct.submit_task(task_spec_from_msg(m))
        elif t.endswith('/Demonstration'):
            direct.submit_demo(demo_from_msg(m))
        direct.step()
    learner = engine._model.learner
    for g, names in NAMES.items():
        assert learner.feature_names(g) == tuple(names)
        np.testing.assert_array_equal(learner.group(g).psi0,
                                      correspondence_map(names, VOCAB, len(VOCAB)))
    # the map lines the groups up: outer colour 0 at distance 3 is one latent coordinate
    j = VOCAB.index('outer0_d3')
    for g, names in NAMES.items():
        assert learner.group(g).psi0[names.index('outer0_d3'), j] == 1.0
    for r in engine.rewards():
        np.testing.assert_array_equal(r.theta, direct.reward(r.task_id).theta)


def test_a_copy_without_names_is_refused_nothing_and_stays_unnamed(tmp_path):
    engine, counts = learn_from_bag(str(_unnamed_bag(tmp_path)), dataclasses.replace(
        _config(), psi_prior='initial', feature_vocabulary='', latent_dim=6))
    assert counts['tasks'] == 8 and engine.stats()['rejected_total'] == 0
    assert all(engine._model.learner.feature_names(g) == () for g in NAMES)


def test_generate_names_objectworld_features_and_refuses_domains_without_names(tmp_path,
                                                                               capsys):
    from elirl_ros.offline.generate import main
    out = tmp_path / 'named.mcap'
    assert main(['--domain', 'objectworld', '--size', '6', '--tasks', '2', '--demos', '1',
                 '--feature-names', str(out)]) == 0
    with BagReader(out) as r:
        names = [list(cdr.deserialize(m.data, TASK).feature_names) for m in r.messages()
                 if m.type_name == TASK]
    assert names == [objectworld_feature_names(6, 5, 2)] * 2
    assert main(['--domain', 'highway', '--tasks', '1', '--feature-names',
                 str(tmp_path / 'h.mcap')]) == 1
    assert "domain 'highway' has no feature names" in capsys.readouterr().err
    assert not (tmp_path / 'h.mcap').exists()
