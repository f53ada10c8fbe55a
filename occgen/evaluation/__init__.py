"""Face verification under occlusion, with and without active perception (``occgen eval``).

``config``
    the evaluation's settings (``EvalConfig``);
``protocols``
    readers of the LFW, CPLFW and insightface ``.bin`` pair lists;
``probes``
    the faces aligned once, the occluding objects, and the occluder settings the probes are drawn with;
``active``
    probes occluded by the simulator, and the movement policies of the paper's Table II;
``policy``
    what train apdc fits for evaluation: the closed loop's stopping rule, the verification threshold;
``verification``, ``statistics``
    the insightface 10-fold accuracy, ROC figures; intervals and McNemar's test;
``tables``
    each method scored pair by pair: Tables I and II, the breakdowns, the full method's misses;
``report``, ``misses``, ``paper``
    the report's files; the misses' causes; the paper's figures beside ours;
``evaluate``
    the run that writes both tables (report.json, report.md, a plot and a preview sheet).
"""
