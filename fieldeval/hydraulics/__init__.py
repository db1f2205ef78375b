"""Boom hydraulics: valve response-time fit (Zhou 2021 Eq 4-5), the pump/boom/nozzle model
(``boom``, with an optional relief valve), its simulation, identification, cascaded pressure
control with feed-forward (Nasir 2023 Eq 8-11) and the control indices (Nasir Tables 6-7)."""
