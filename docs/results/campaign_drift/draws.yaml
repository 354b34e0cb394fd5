controllers:
- multistage_1
- multistage_1_adaptive
duration: 150.0
campaign:
  seed: 2026
  draws: 10
  outside: []
  redrawn_starts: 0
  outside_share: 0.0
  limits: {}
  realtime: []
cases:
- id: draw0000
  E0: 3.7157392547017447
  c_tilde: 0.02739696080003041
  x0_deg:
  - 32.361266
  - -16.135779
  - 168.106392
  wind:
    kind: sinusoid
    mean: 9.80361040686091
    amplitude: 1.8525026355402403
    frequency: 0.1032376001464477
    phase: 1.8253799738128214
    turbulence:
      intensity: 0.1357715755015761
      length_scale: 200.0
      seed: 1548783626
  noise_std_deg:
  - 0.1
  - 0.1
  - 0.2
  noise_seed: 681453181
  drift:
    E0_rate: -0.01
- id: draw0001
  E0: 6.7601588413129345
  c_tilde: 0.03103924714659856
  x0_deg:
  - 30.071011
  - 26.911445
  - -46.462935
  wind:
    kind: sinusoid
    mean: 12.327875728820693
    amplitude: 4.718956355865817
    frequency: 0.1646224783375486
    phase: -2.050795118381403
    turbulence:
      intensity: 0.09765208376735789
      length_scale: 200.0
      seed: 452254632
  noise_std_deg:
  - 0.1
  - 0.1
  - 0.2
  noise_seed: 188724204
  drift:
    E0_rate: -0.01
- id: draw0002
  E0: 3.3476346232672554
  c_tilde: 0.026551151417783376
  x0_deg:
  - 26.722259
  - 5.809371
  - 48.114663
  wind:
    kind: sinusoid
    mean: 9.366103868627329
    amplitude: 2.9435311703527747
    frequency: 0.07512606621332828
    phase: 2.5348748731857107
    turbulence:
      intensity: 0.12264711758449616
      length_scale: 200.0
      seed: 400379025
  noise_std_deg:
  - 0.1
  - 0.1
  - 0.2
  noise_seed: 161850108
  drift:
    E0_rate: -0.01
- id: draw0003
  E0: 3.3746374196660116
  c_tilde: 0.03187983061109709
  x0_deg:
  - 27.911493
  - 0.111639
  - 178.7344
  wind:
    kind: sinusoid
    mean: 12.779090519569182
    amplitude: 4.6205567706690465
    frequency: 0.06118625181890934
    phase: -1.5876134081524687
    turbulence:
      intensity: 0.11490114291665578
      length_scale: 200.0
      seed: 1954029360
  noise_std_deg:
  - 0.1
  - 0.1
  - 0.2
  noise_seed: 1967078286
  drift:
    E0_rate: -0.01
- id: draw0004
  E0: 4.499621129928993
  c_tilde: 0.017270888109228465
  x0_deg:
  - 22.054564
  - 6.13894
  - -141.435663
  wind:
    kind: sinusoid
    mean: 11.684769730216818
    amplitude: 2.1211523118043423
    frequency: 0.11394492926821281
    phase: -2.638478042707898
    turbulence:
      intensity: 0.05231127753991494
      length_scale: 200.0
      seed: 1319272444
  noise_std_deg:
  - 0.1
  - 0.1
  - 0.2
  noise_seed: 1710269557
  drift:
    E0_rate: -0.01
- id: draw0005
  E0: 3.928152960989699
  c_tilde: 0.039625273227013556
  x0_deg:
  - 27.832906
  - -37.537766
  - -123.935313
  wind:
    kind: sinusoid
    mean: 9.389744389178325
    amplitude: 0.051436471102953574
    frequency: 0.05136242030822891
    phase: 1.7857369766524176
    turbulence:
      intensity: 0.1282025952356269
      length_scale: 200.0
      seed: 1661566602
  noise_std_deg:
  - 0.1
  - 0.1
  - 0.2
  noise_seed: 301807118
  drift:
    E0_rate: -0.01
- id: draw0006
  E0: 5.3575115285957375
  c_tilde: 0.006836969330696065
  x0_deg:
  - 32.150673
  - 34.937221
  - 31.469434
  wind:
    kind: sinusoid
    mean: 10.887621560268773
    amplitude: 4.455223340923055
    frequency: 0.15026828264049075
    phase: 1.9511474496406995
    turbulence:
      intensity: 0.11619876820213451
      length_scale: 200.0
      seed: 1852135459
  noise_std_deg:
  - 0.1
  - 0.1
  - 0.2
  noise_seed: 930456612
  drift:
    E0_rate: -0.01
- id: draw0007
  E0: 4.832115552575623
  c_tilde: 0.028263412708076446
  x0_deg:
  - 34.336577
  - 11.319005
  - -122.555334
  wind:
    kind: sinusoid
    mean: 7.577461147520282
    amplitude: 3.5279633669190105
    frequency: 0.18504725528093036
    phase: 1.7502545870573076
    turbulence:
      intensity: 0.05780417992848035
      length_scale: 200.0
      seed: 654963249
  noise_std_deg:
  - 0.1
  - 0.1
  - 0.2
  noise_seed: 829966645
  drift:
    E0_rate: -0.01
- id: draw0008
  E0: 4.700563968854047
  c_tilde: 0.00786648262024989
  x0_deg:
  - 33.328204
  - -10.757264
  - 18.353323
  wind:
    kind: sinusoid
    mean: 11.73656171711919
    amplitude: 3.469003226194106
    frequency: 0.06451033994604853
    phase: -1.0429406691773258
    turbulence:
      intensity: 0.07315150201113998
      length_scale: 200.0
      seed: 807478183
  noise_std_deg:
  - 0.1
  - 0.1
  - 0.2
  noise_seed: 806728650
  drift:
    E0_rate: -0.01
- id: draw0009
  E0: 5.232145967454404
  c_tilde: 0.03726886892742734
  x0_deg:
  - 32.117382
  - -6.370224
  - 105.388866
  wind:
    kind: sinusoid
    mean: 12.405128860334948
    amplitude: 1.9833416300873197
    frequency: 0.18208898722725936
    phase: 0.29277863737750653
    turbulence:
      intensity: 0.09603172716179308
      length_scale: 200.0
      seed: 2089793300
  noise_std_deg:
  - 0.1
  - 0.1
  - 0.2
  noise_seed: 789179722
  drift:
    E0_rate: -0.01
