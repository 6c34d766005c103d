"""Numbers the paper reports, for side-by-side comparison (never used to tune anything).

OCR notes (docs/paper.md §7): Table 1's 27-neuron MSE 9.65e-8 is probably 9.65e-5; Table 5's DRNN
step-3 training MSE 9.10e-1 is probably 9.10e-3; Tables 2 and 4 lost their values in the OCR.
"""

TABLE1 = {  # hidden neurons: (training MSE, training time in s)
    7: (9.7927e-5, 658.28),
    27: (9.6511e-8, 978.12),
    43: (9.4508e-5, 1804.05),
}

TABLE5 = {  # step: (DRNN train, DRNN test, HCDRNN train, HCDRNN test)
    1: (1.7545e-6, 4.2148e-5, 3.8214e-8, 1.1284e-7),
    2: (7.2561e-4, 6.7316e-3, 9.1852e-8, 5.6371e-7),
    3: (9.1027e-1, 1.4111e-1, 6.2379e-7, 9.0141e-7),
}

TABLE3 = {"x": (-1.01e-8, 2.03e-8), "y": (-1.01e-6, 1.88e-6), "z": (-0.79e-5, 1.05e-5)}  # two-frequency path

SINUSOID_ERROR_RANGE = (-5.625e-3, 0.015e-3)  # path (27), all three axes, from the text
STEP_ERROR_RANGE = (-5.1, 5.5)  # path (29), "[-5.1-5.5]" in the text, units unclear (cm?)
DISTURBANCE_ERROR_RANGE = (-6e-4, -3e-3)  # Fig. 13(a), as printed

TABLE6 = {  # IAE (eq. 25), experiment unspecified in the paper; keyed by controller id (hcdrnn.control.registry)
    "pid": 3.2e-4,
    "sliding_mode": 2.8e-5,
    "fuzzy_nmpc": 4.6e-6,
    "drnn_nmpc": 1.9e-3,
    "hcdrnn_nmpc": 2.9e-8,
}
