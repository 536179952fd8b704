"""ActiveNav's research wing: the paper's experiments, the recipes, the eat_disks investigation and the
simulator's research tools, each one command of `activenav-research`.

The wing imports the product (`protocol`, `simulator_server`, `prediction_server`, `agent_client`); the
product never imports the wing (`tests/test_layering.py` reads every import to keep it so).
"""
