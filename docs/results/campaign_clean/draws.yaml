controllers:
- standard_1
- multistage_1
- multistage_2
duration: 150.0
campaign:
  seed: 2026
  draws: 40
  outside: []
  redrawn_starts: 4
  outside_share: 0.0
  limits:
    multistage_2: 20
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
- id: draw0010
  E0: 5.484853062874151
  c_tilde: 0.024263450593236993
  x0_deg:
  - 23.863421
  - -38.161002
  - -131.273211
  wind:
    kind: sinusoid
    mean: 9.850798932222101
    amplitude: 1.538188416228451
    frequency: 0.1249877054638062
    phase: 0.6452219421029932
    turbulence:
      intensity: 0.11357501409356414
      length_scale: 200.0
      seed: 273210166
- id: draw0011
  E0: 4.165075060986041
  c_tilde: 0.039663603910631076
  x0_deg:
  - 21.416902
  - -13.580967
  - 47.874996
  wind:
    kind: sinusoid
    mean: 9.246613773743292
    amplitude: 2.604177414615288
    frequency: 0.13358277840155783
    phase: 2.7768219539955172
    turbulence:
      intensity: 0.102344873551746
      length_scale: 200.0
      seed: 184694207
- id: draw0012
  E0: 3.437887002210011
  c_tilde: 0.022152962983270495
  x0_deg:
  - 22.292091
  - -35.451182
  - 47.311028
  wind:
    kind: sinusoid
    mean: 9.383176483581241
    amplitude: 2.563984138372311
    frequency: 0.060783491182515616
    phase: -1.7110294044105054
    turbulence:
      intensity: 0.006345587950552045
      length_scale: 200.0
      seed: 1932380587
- id: draw0013
  E0: 6.081831382276233
  c_tilde: 0.031783649825721544
  x0_deg:
  - 30.458141
  - 20.917187
  - -66.850769
  wind:
    kind: sinusoid
    mean: 11.947408923818568
    amplitude: 1.6230384934642612
    frequency: 0.17297680352872696
    phase: 1.1235626803155823
    turbulence:
      intensity: 0.018319246126627334
      length_scale: 200.0
      seed: 269497700
- id: draw0014
  E0: 6.034883227478546
  c_tilde: 0.008224489780336845
  x0_deg:
  - 39.588643
  - 22.262965
  - -134.295671
  wind:
    kind: sinusoid
    mean: 7.98691250071777
    amplitude: 0.7569101434142778
    frequency: 0.17379603364341012
    phase: 1.8367336340831324
    turbulence:
      intensity: 0.13922035149582962
      length_scale: 200.0
      seed: 1782851745
- id: draw0015
  E0: 5.789918657607894
  c_tilde: 0.037035514864926816
  x0_deg:
  - 37.58146
  - -25.831764
  - 98.92127
  wind:
    kind: sinusoid
    mean: 10.797725556512715
    amplitude: 0.8060462820698361
    frequency: 0.1295736884926913
    phase: 2.3695191207923063
    turbulence:
      intensity: 0.13440407191118664
      length_scale: 200.0
      seed: 1202615542
- id: draw0016
  E0: 4.249424364330486
  c_tilde: 0.021352930450781557
  x0_deg:
  - 19.119343
  - -16.192876
  - -101.343507
  wind:
    kind: sinusoid
    mean: 12.260360323147719
    amplitude: 3.440504593421671
    frequency: 0.14369258155181647
    phase: -1.9379985640180335
    turbulence:
      intensity: 0.03305109761573056
      length_scale: 200.0
      seed: 640514413
- id: draw0017
  E0: 5.27552811578843
  c_tilde: 0.024597641597834737
  x0_deg:
  - 31.395293
  - -8.957664
  - 173.079529
  wind:
    kind: sinusoid
    mean: 8.982982376618478
    amplitude: 1.7925785079957468
    frequency: 0.18584393642778285
    phase: 1.1049223391156726
    turbulence:
      intensity: 0.039158605388966594
      length_scale: 200.0
      seed: 784965395
- id: draw0018
  E0: 6.737413455905723
  c_tilde: 0.024197054807042883
  x0_deg:
  - 25.019316
  - 3.67685
  - 42.877247
  wind:
    kind: sinusoid
    mean: 12.145789395536758
    amplitude: 3.0224625553163347
    frequency: 0.12803992340699188
    phase: -2.4470498819442232
    turbulence:
      intensity: 0.027337230280414453
      length_scale: 200.0
      seed: 1082974181
- id: draw0019
  E0: 5.54461181213073
  c_tilde: 0.030077028922808523
  x0_deg:
  - 21.852034
  - 31.703456
  - 140.787903
  wind:
    kind: sinusoid
    mean: 12.996644208437003
    amplitude: 0.9615508126795924
    frequency: 0.08255760837555065
    phase: 0.6739715221669869
    turbulence:
      intensity: 0.03179356317851259
      length_scale: 200.0
      seed: 580703210
- id: draw0020
  E0: 5.229038802328084
  c_tilde: 0.0100190139522349
  x0_deg:
  - 35.664407
  - -20.010809
  - -155.769588
  wind:
    kind: sinusoid
    mean: 7.343529001918026
    amplitude: 1.3471990323752108
    frequency: 0.14155118162868954
    phase: -1.8440668934767908
    turbulence:
      intensity: 0.04737364053938583
      length_scale: 200.0
      seed: 1113704354
- id: draw0021
  E0: 6.023586772595529
  c_tilde: 0.013555565319034922
  x0_deg:
  - 22.853614
  - 31.481597
  - 50.836839
  wind:
    kind: sinusoid
    mean: 9.589424102900686
    amplitude: 4.239538563638255
    frequency: 0.09859318418176943
    phase: 2.543105966047288
    turbulence:
      intensity: 0.09087946391422407
      length_scale: 200.0
      seed: 130869525
- id: draw0022
  E0: 4.11398945698162
  c_tilde: 0.020126457101306023
  x0_deg:
  - 35.145186
  - -2.509303
  - 70.98142
  wind:
    kind: sinusoid
    mean: 11.152788912795298
    amplitude: 3.94636371613497
    frequency: 0.16220485471388324
    phase: -1.4556646439159329
    turbulence:
      intensity: 0.03268704110259662
      length_scale: 200.0
      seed: 1897716815
- id: draw0023
  E0: 5.077581644769397
  c_tilde: 0.009196984960054558
  x0_deg:
  - 36.191726
  - -9.548814
  - 78.910341
  wind:
    kind: sinusoid
    mean: 8.380503441309601
    amplitude: 0.4585687285229889
    frequency: 0.13360134922509606
    phase: -2.7093548469973605
    turbulence:
      intensity: 0.13330464606034675
      length_scale: 200.0
      seed: 1811991833
- id: draw0024
  E0: 6.531479318624049
  c_tilde: 0.023513779668536832
  x0_deg:
  - 36.086917
  - -37.834274
  - 110.350566
  wind:
    kind: sinusoid
    mean: 8.121219622748768
    amplitude: 3.5830649722143955
    frequency: 0.08615951973479286
    phase: -0.6358358651289784
    turbulence:
      intensity: 0.0943991629912255
      length_scale: 200.0
      seed: 191153014
- id: draw0025
  E0: 6.612735424722912
  c_tilde: 0.008971390865670165
  x0_deg:
  - 33.44435
  - 22.766197
  - 155.588381
  wind:
    kind: sinusoid
    mean: 9.472568863886284
    amplitude: 1.4991246789269697
    frequency: 0.16614123714498233
    phase: -1.6259380203409137
    turbulence:
      intensity: 0.002311571573852167
      length_scale: 200.0
      seed: 1591163935
- id: draw0026
  E0: 6.390165707517981
  c_tilde: 0.035561534029043156
  x0_deg:
  - 21.713252
  - 19.039211
  - -47.592275
  wind:
    kind: sinusoid
    mean: 11.568965756927598
    amplitude: 3.2395503885952337
    frequency: 0.18270721320033678
    phase: 1.6583176031044848
    turbulence:
      intensity: 0.006851271219518595
      length_scale: 200.0
      seed: 51857683
- id: draw0027
  E0: 5.329307142265887
  c_tilde: 0.024490590692908966
  x0_deg:
  - 33.005889
  - -24.188503
  - -126.712161
  wind:
    kind: sinusoid
    mean: 10.498369751160247
    amplitude: 2.845253283470925
    frequency: 0.05657034320756658
    phase: 1.7085775540117476
    turbulence:
      intensity: 0.08235227033455965
      length_scale: 200.0
      seed: 1679779201
- id: draw0028
  E0: 5.081258295925369
  c_tilde: 0.023820609893079315
  x0_deg:
  - 19.381714
  - -10.468949
  - 107.15009
  wind:
    kind: sinusoid
    mean: 10.212725610507636
    amplitude: 3.961188777951323
    frequency: 0.10691075357227416
    phase: -2.779091552370263
    turbulence:
      intensity: 0.11235653487468851
      length_scale: 200.0
      seed: 372989084
- id: draw0029
  E0: 4.852038402474701
  c_tilde: 0.03554937022381539
  x0_deg:
  - 18.689023
  - -28.251782
  - -84.734699
  wind:
    kind: sinusoid
    mean: 9.107077833395588
    amplitude: 2.229926164940872
    frequency: 0.17482206123685815
    phase: -0.955563064232122
    turbulence:
      intensity: 0.09374807981474456
      length_scale: 200.0
      seed: 631202726
- id: draw0030
  E0: 5.128697802301523
  c_tilde: 0.020009110179866865
  x0_deg:
  - 23.704739
  - -17.726106
  - -70.39297
  wind:
    kind: sinusoid
    mean: 11.63400830587304
    amplitude: 2.207993651771848
    frequency: 0.10329805549088283
    phase: 0.25344395490994165
    turbulence:
      intensity: 0.10312642195810444
      length_scale: 200.0
      seed: 1921855745
- id: draw0031
  E0: 6.755427727796036
  c_tilde: 0.035893682647590706
  x0_deg:
  - 37.029777
  - 16.706669
  - -9.965246
  wind:
    kind: sinusoid
    mean: 9.32732528674874
    amplitude: 0.13711545660053448
    frequency: 0.09656173557661801
    phase: 1.5793384402724104
    turbulence:
      intensity: 0.029440563113254464
      length_scale: 200.0
      seed: 1269113043
- id: draw0032
  E0: 3.7778312646919767
  c_tilde: 0.028057410166537483
  x0_deg:
  - 34.151288
  - 25.980417
  - 154.573388
  wind:
    kind: sinusoid
    mean: 12.962181748134405
    amplitude: 4.9161353164134045
    frequency: 0.17668400210214175
    phase: -1.8583976981203338
    turbulence:
      intensity: 0.0008028333635291429
      length_scale: 200.0
      seed: 598263602
- id: draw0033
  E0: 3.8213330173506774
  c_tilde: 0.022087412080716698
  x0_deg:
  - 35.245906
  - -16.117367
  - 123.7865
  wind:
    kind: sinusoid
    mean: 7.4410546023386654
    amplitude: 1.2458814241801242
    frequency: 0.16620658863393434
    phase: 2.9296505028081663
    turbulence:
      intensity: 0.014859166047015543
      length_scale: 200.0
      seed: 1990180812
- id: draw0034
  E0: 5.985784574605102
  c_tilde: 0.0074861147392661295
  x0_deg:
  - 24.443041
  - -24.266304
  - -117.838784
  wind:
    kind: sinusoid
    mean: 10.205021539130737
    amplitude: 1.0968890343317028
    frequency: 0.16995266518266838
    phase: 0.44559007330890044
    turbulence:
      intensity: 0.12553431100738988
      length_scale: 200.0
      seed: 1659883596
- id: draw0035
  E0: 6.286979746903297
  c_tilde: 0.012231891643872294
  x0_deg:
  - 37.690781
  - -28.866921
  - -27.774688
  wind:
    kind: sinusoid
    mean: 7.84230934928393
    amplitude: 2.924158195366963
    frequency: 0.19070367771079566
    phase: -1.2945919648208568
    turbulence:
      intensity: 0.028859327421073364
      length_scale: 200.0
      seed: 1489297884
- id: draw0036
  E0: 6.536185920966805
  c_tilde: 0.011732858862096227
  x0_deg:
  - 21.543383
  - 3.660167
  - -12.185048
  wind:
    kind: sinusoid
    mean: 10.805687225696712
    amplitude: 3.0468244231127755
    frequency: 0.05635733552902067
    phase: -0.9790437270460006
    turbulence:
      intensity: 0.08346953408910107
      length_scale: 200.0
      seed: 1998147234
- id: draw0037
  E0: 3.955655964265142
  c_tilde: 0.03947752999294768
  x0_deg:
  - 38.860801
  - -2.230064
  - -4.416773
  wind:
    kind: sinusoid
    mean: 11.981518892295384
    amplitude: 3.358337303842396
    frequency: 0.1696562025529535
    phase: 1.1366630007591825
    turbulence:
      intensity: 0.10196917995779316
      length_scale: 200.0
      seed: 68513484
- id: draw0038
  E0: 6.617105692508169
  c_tilde: 0.03627761723799595
  x0_deg:
  - 23.949418
  - -39.850447
  - 49.336029
  wind:
    kind: sinusoid
    mean: 9.335461936019668
    amplitude: 3.2465714635128498
    frequency: 0.06899657428939536
    phase: -1.279954639153181
    turbulence:
      intensity: 0.07888474344212161
      length_scale: 200.0
      seed: 1201373224
- id: draw0039
  E0: 3.082003396115076
  c_tilde: 0.020378814765440487
  x0_deg:
  - 30.791098
  - -35.14426
  - 3.770413
  wind:
    kind: sinusoid
    mean: 9.598210574244643
    amplitude: 3.52021513517669
    frequency: 0.11139315546105585
    phase: -1.5396920142213684
    turbulence:
      intensity: 0.11489632963543783
      length_scale: 200.0
      seed: 114674126
