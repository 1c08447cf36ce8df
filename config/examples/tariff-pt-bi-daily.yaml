# The reference site (the embedded defaults) under ERSE's BTN bi-horário tariff, daily cycle: vazio 22:00-08:00
# every day, fora de vazio 08:00-22:00 (config/erse.py, docs/tariffs.md). Illustrative prices [EUR/kWh], not
# a supplier's offer; export earns nothing, no standing charge.
#   vrfb-ems simulate --config config/examples/tariff-pt-bi-daily.yaml --out out/bi-daily
version: 1

tariff:
  name: "ERSE BTN bi-horário, ciclo diário (illustrative prices)"
  holidays:
    country: PT
    treat_as: weekday          # no difference in a daily cycle; ERSE's holiday rule is UNCONFIRMED
  schedules:
    - type: bi-horario         # in force from the start of any record (no from date)
      cycle: daily
      import_eur_per_kwh:
        fora_vazio: 0.1815
        vazio: 0.0958
      export_eur_per_kwh: 0.0
      standing_eur_per_day: 0.0
