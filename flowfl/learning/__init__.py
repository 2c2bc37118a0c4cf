"""What a robot learns with, and the FL server's rounds: pure logic, no sockets, clocks or threads.

The virtual stigmergy (`stigmergy`), its entries' checks (`entry_checks`), the one check of an
update that they, FedAvg and the FL server share (`update_check`), the barrier (`barrier`),
the round scheduler of paper Fig. 3 (`scheduling`) with its two boards (`stigmergy_board`:
serverless Flow-FL, its relay bookkeeping in `relay`; `server_board`: a robot's side of FL with a
server), FedAvg (`fedavg`), the
FL server's core (`fl_server`), the forecasters (`model`), the local epoch (`training`) and the
train/test split in time (`timesplit`), the plug-in seams for the aggregation rule and the
forecaster (`plugins`) and their contract probes (`plugin_checks`). Robots, the FL server process
and replay all run these.
"""
