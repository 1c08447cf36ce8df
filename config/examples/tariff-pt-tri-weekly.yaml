# The reference site (the embedded defaults) under ERSE's BTN tri-horário tariff, weekly cycle: ponta, cheias
# and vazio by the day of the week and the legal winter/summer time (config/erse.py, docs/tariffs.md).
# Illustrative prices [EUR/kWh], not a supplier's offer; export earns nothing, no standing charge.
#   vrfb-ems simulate --config config/examples/tariff-pt-tri-weekly.yaml --out out/tri-weekly
version: 1

tariff:
  name: "ERSE BTN tri-horário, ciclo semanal (illustrative prices)"
  holidays:
    country: PT                # Portuguese national holidays (python-holidays)
    treat_as: weekday          # UNCONFIRMED: pyerse counts a holiday as its weekday; "sunday" is the other reading
  schedules:
    - type: tri-horario        # in force from the start of any record (no from date)
      cycle: weekly
      import_eur_per_kwh:
        ponta: 0.2336
        cheias: 0.1710
        vazio: 0.1073
      export_eur_per_kwh: 0.0
      standing_eur_per_day: 0.0
    # ERSE's new mainland schedules (from 2027-04-01; BTN meters migrate between 2027-07-01 and 2027-12-31)
    # would follow as a further entry with its date, e.g.:
    # - from: 2027-07-01
    #   type: custom
    #   days: [...]
