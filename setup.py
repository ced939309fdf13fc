"""Build script of the elirl_ros ament_python package."""

from glob import glob

from setuptools import find_packages, setup

package_name = 'elirl_ros'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test', 'test.*']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config',
         sorted(glob('config/*.yaml') + glob('config/*.xml') + glob('config/*.rviz')
                + glob('config/*.json'))),
        ('share/' + package_name + '/launch', sorted(glob('launch/*.launch.py'))),
        ('share/' + package_name + '/bags', sorted(glob('bags/*.mcap'))),
        # The elirl_msgs definitions, read at run time by the ROS-free bag layer
        # (elirl_ros.bag.schemas), so bags are written and read without elirl_msgs built.
        ('share/' + package_name + '/interfaces/elirl_msgs/msg',
         sorted(glob('msg_schemas/msg/*.msg'))),
        ('share/' + package_name + '/interfaces/elirl_msgs/srv',
         sorted(glob('msg_schemas/srv/*.srv'))),
        ('share/' + package_name + '/interfaces/elirl_msgs/action',
         sorted(glob('msg_schemas/action/*.action'))),
    ],
    package_data={
        # PEP 561: the package is typed (mypy runs as a test, test/test_types.py)
        package_name: ['py.typed'],
        # std_msgs/Header and builtin_interfaces/Time (Jazzy files), the dependencies.
        'elirl_ros.bag': ['msg_deps/*/msg/*.msg'],
    },
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='elirl_ros maintainers',
    maintainer_email='maintainers@elirl-ros.org',
    description='Lifelong inverse reinforcement learning (ELIRL) as a ROS 2 node.',
    license='BSD-3-Clause',
    tests_require=['pytest'],
    entry_points={
        'console_scripts': [
            'learner = elirl_ros.node.learner:main',
            'managed_learner = elirl_ros.node.managed:main',
            'record = elirl_ros.node.record:main',
            'replay = elirl_ros.node.replay:main',
            'fitter = elirl_ros.node.fitter:main',
        ],
    },
)
