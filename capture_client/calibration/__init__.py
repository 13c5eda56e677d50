"""Studio calibration: every pair calibrated and placed in one studio frame, from board views.

``relief calibrate studio`` runs these steps, one module each:

1. :mod:`~capture_client.calibration.views`: the board found in each frame of a pair, and
   which views to keep (a view is kept when it adds coverage of the image, tilt or distance);
2. :mod:`~capture_client.calibration.capture`: every pair's own sources read at once, frames
   grouped by trigger index (the same instant in every pair), progress and coverage shown;
   the board held still at the origin placements, and frames where two pairs see it, are
   kept apart; or one pair's views on its own client PC, saved for the studio run;
3. ``capture_client.calibrate.calibrate_views``: each pair's intrinsics and left -> right
   extrinsics (OpenCV);
4. :mod:`~capture_client.calibration.registration`: every pair's pose in the studio frame
   (``common.studio_frame``) from the origin placements and the shared views, then one bundle
   adjustment of the whole studio (every camera, pair and board pose), with each pose's
   uncertainty;
5. :mod:`~capture_client.calibration.check`: the crew's check: where two pairs see the same
   board corner, how far apart they place it; the refusals;
6. :mod:`~capture_client.calibration.studio`: the command, the calibration files and the
   report.
"""
