"""Face verification under occlusion, with and without active perception (``occgen eval``).

``protocols``
    readers of the LFW, CPLFW and insightface ``.bin`` pair lists;
``verification``
    the insightface 10-fold accuracy;
``active``
    probes occluded by the simulator, and the movement policies of the paper's Table II;
``evaluate``
    the run that writes both tables (report.json, report.md, a plot and a preview sheet).
"""
