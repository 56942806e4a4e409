"""The regional network as a microscopic simulation in Eclipse SUMO (issue 16).

* `scenario`: the street grid, regions, stations and demand, generated from a network file;
* `bridge`: `SumoPlant`, which steps SUMO one sampling interval at a time, measures the
  same `PlantState` as the plant and applies a `PlantCommand`, with its book of vehicles
  (`fleet`) and the parts of the command it applies in SUMO: route guidance (`guidance`),
  charging stations (`stations`) and perimeter metering (`metering`);
* `calibration`: a triangular MFD per region fitted from uncontrolled SUMO runs.

SUMO (`eclipse-sumo`, `libsumo`, `sumolib`) is imported only by these modules, so the rest
of the package works without it.
"""
